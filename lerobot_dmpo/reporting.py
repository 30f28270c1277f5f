"""Small helpers shared by the demo job and the benchmarks: running the CLIs, log parsing,
intervals, plots."""

from __future__ import annotations

import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .envs.tasks import held_out_seed  # noqa: F401  (re-exported for the demo and the benchmarks)

_TRAIN_LINE = re.compile(r"\bstep:(\d+[KMB]?)\s.*?\bloss:([0-9.eE+-]+)")
_METRIC = re.compile(r"(?<![a-z_/])([a-z_/]+):([0-9.eE+-]+)")


def _parse_count(s: str) -> int:
    mult = {"K": 1_000, "M": 1_000_000, "B": 1_000_000_000}
    return int(float(s[:-1]) * mult[s[-1]]) if s[-1] in mult else int(s)


def parse_train_log(text: str) -> list[dict[str, float]]:
    """The periodic ``step:... loss:... meanflow_loss:...`` lines of ``lerobot-train`` as dicts."""
    rows = []
    for line in text.splitlines():
        m = _TRAIN_LINE.search(line)
        if not m:
            continue
        row = {"step": float(_parse_count(m.group(1)))}
        for key, val in _METRIC.findall(line[m.start():]):
            if key != "step":
                try:
                    row[key] = float(val)
                except ValueError:
                    continue
        rows.append(row)
    return rows


def cpu_model() -> str:
    """The CPU's model name (for benchmark headers)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (in [0, 1])."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # at k = 0 or k = n one bound is exactly 0 or 1 (the float sum lands a hair inside it)
    return (0.0 if successes == 0 else max(0.0, centre - half), 1.0 if successes == n else min(1.0, centre + half))


def mcnemar_exact(only_b: int, only_a: int) -> float:
    """Two-sided exact McNemar p-value of a paired comparison of two policies on the same episodes:
    ``only_b`` episodes only policy B solved, ``only_a`` only A solved (the episodes both or neither solved
    carry no information). Under "no difference" each discordant episode is a fair coin."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_b} and {only_a}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


def check_held_out(dataset_root: str | os.PathLike, eval_dir: str | os.PathLike) -> dict[str, list[int]]:
    """Raise if an episode ``lerobot-eval`` wrote to ``eval_dir`` used an env seed that ``dmpo-record``
    recorded in ``dataset_root``; returns the ``[min, max]`` of both seed sets."""
    sidecar = json.loads((Path(dataset_root) / "meta" / "dmpo_record.json").read_text())
    recorded = {int(e["env_seed"]) for e in sidecar["episodes"]}
    evaluated = read_eval_info(Path(eval_dir))["env_seeds"]
    if not evaluated or any(s is None for s in evaluated):
        raise ValueError(f"{eval_dir}/eval_info.json does not list a seed per episode; cannot check it is held out")
    overlap = sorted(recorded & {int(s) for s in evaluated})
    if overlap:
        raise ValueError(f"evaluation in {eval_dir} used env seeds {overlap[:10]} that the demonstrations in "
                         f"{dataset_root} were recorded with: the score would not be held out")
    return {"recorded_seeds": [min(recorded), max(recorded)], "eval_seeds": [min(evaluated), max(evaluated)]}


def eval_episodes(info: dict) -> list[dict]:
    """The per-episode rows (``success``, ``sum_reward``, ``seed``, ...) of a ``lerobot-eval``
    ``eval_info.json``: LeRobot 0.7 nests them per task (``per_task[i].metrics.per_episode``)."""
    rows = list(info.get("per_episode") or [])
    for task in info.get("per_task") or []:
        rows.extend(task.get("metrics", {}).get("per_episode") or [])
    return rows


def read_eval_info(eval_dir: Path) -> dict:
    """Success rate (with its 95% Wilson interval), return, episode count and the env seeds of a
    ``lerobot-eval`` output folder."""
    info = json.loads((Path(eval_dir) / "eval_info.json").read_text())
    overall = info.get("overall", info.get("aggregated", {}))
    per_ep = eval_episodes(info)
    successes = [bool(e.get("success")) for e in per_ep if "success" in e]
    n = len(successes) or int(overall.get("n_episodes", 0))
    k = sum(successes) if successes else round(overall.get("pc_success", 0.0) / 100 * n)
    lo, hi = wilson_interval(k, n)
    return {
        "success_rate": overall.get("pc_success", float("nan")) / 100,
        "ci95": (lo, hi),
        "n_episodes": n,
        "successes": k,
        "avg_sum_reward": overall.get("avg_sum_reward", float("nan")),
        "env_seeds": [e.get("seed") for e in per_ep],
        "episode_successes": successes,  # aligned with env_seeds (paired comparisons of two evaluations)
    }


def plot_curves(path: Path, series: dict[str, tuple[list[float], list[float]]], *, xlabel: str, ylabel: str,
                title: str, logy: bool = False) -> Path:
    """Line plot of named ``(x, y)`` series to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for name, (x, y) in series.items():
        ax.plot(x, y, label=name, marker="o" if len(x) < 30 else None, ms=3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bars(path: Path, labels: list[str], values: list[float], *, ylabel: str, title: str,
              errors: list[tuple[float, float]] | None = None, logy: bool = False,
              ylim: tuple[float, float] | None = None) -> Path:
    """Bar chart (optionally with asymmetric error bars given as (low, high) absolute values)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    yerr = None
    if errors is not None:
        yerr = [[v - lo for v, (lo, _) in zip(values, errors, strict=True)],
                [hi - v for v, (_, hi) in zip(values, errors, strict=True)]]
    bars = ax.bar(labels, values, yerr=yerr, capsize=4, color="#4C72B0")
    for b, v in zip(bars, values, strict=True):
        ax.annotate(f"{v:.3g}", (b.get_x() + b.get_width() * 0.3, b.get_height()), ha="center", va="bottom",
                    fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy:
        ax.set_yscale("log")
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- running the CLIs
def prepare_output_dir(out: str | os.PathLike, overwrite: bool) -> Path:
    """Absolute ``out`` with an empty ``logs/`` in it; an existing ``out`` is kept unless ``overwrite``."""
    out = Path(out).resolve()
    if out.exists():
        if not overwrite:
            raise SystemExit(f"{out} exists; pass --overwrite to replace it or choose another --out")
        shutil.rmtree(out)
    (out / "logs").mkdir(parents=True)
    return out


def cli_env(threads: int, *, progress: bool = False) -> dict[str, str]:
    """Environment of a pipeline step: offline Hub, no wandb, ``threads`` BLAS/OpenMP threads (on 2
    cores two unpinned torch processes thrash), tqdm bars only when ``progress``."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONUNBUFFERED": "1"}
    if not progress:
        env["TQDM_DISABLE"] = "1"
    return env


CPU_SECONDS_TAG = "[run_logged] cpu_seconds:"


def cpu_seconds(log_text: str) -> float | None:
    """CPU seconds (user + system) of a command run by :func:`run_logged`, from its log."""
    for line in reversed(log_text.splitlines()):
        if line.startswith(CPU_SECONDS_TAG):
            return float(line.split()[-1])
    return None


def run_logged(cmd: list[str], log: str | os.PathLike, *, threads: int, echo: bool = False,
               verbose: bool = True) -> float:
    """Run ``cmd`` (a console script of this venv, or any command) with its output in ``log``, also on
    stdout when ``echo``; returns the wall time in seconds and raises ``RuntimeError`` with the log's
    last lines when the command fails. ``verbose`` prints the command and its time. Without ``echo`` the
    log ends with the command's CPU seconds (user + system, read back by :func:`cpu_seconds`)."""
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    exe = Path(sys.executable).parent / cmd[0]
    full = [str(exe) if exe.exists() else cmd[0], *cmd[1:]]
    if verbose:
        print(f"$ {' '.join(full)}\n  (log: {log})", flush=True)
    t0 = time.perf_counter()
    with open(log, "wb") as f:
        f.write(("$ " + " ".join(full) + "\n\n").encode())
        f.flush()
        if echo:  # raw bytes, so progress bars redraw in place ("\r") instead of one line per update
            with subprocess.Popen(full, env=cli_env(threads, progress=True), stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT) as proc:
                for chunk in iter(lambda: proc.stdout.read1(65536), b""):
                    sys.stdout.buffer.write(chunk)
                    sys.stdout.flush()
                    f.write(chunk)
            rc = proc.returncode
        else:
            proc = subprocess.Popen(full, env=cli_env(threads), stdout=f, stderr=subprocess.STDOUT)
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own CPU time (threads run side by side)
            proc.returncode = rc = os.waitstatus_to_exitcode(status)
            f.write(f"\n{CPU_SECONDS_TAG} {usage.ru_utime + usage.ru_stime:.1f}\n".encode())
    seconds = time.perf_counter() - t0
    if rc != 0:
        tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-30:])
        raise RuntimeError(f"step failed ({rc}) after {seconds:.0f} s: {' '.join(full)}\n"
                           f"--- last lines of {log} ---\n{tail}")
    if verbose:
        print(f"  done in {seconds:.0f} s", flush=True)
    return seconds


def lerobot_train_command(data: str | os.PathLike, out: str | os.PathLike, *, steps: int, batch_size: int,
                          seed: int, policy: Sequence[str] = ("--policy.type=dmpo",), extra_args: Sequence[str] = (),
                          log_freq: int | None = None, save_freq: int | None = None) -> list[str]:
    """The ``lerobot-train`` command line of one CPU run on a local LeRobotDataset (no env evaluation, a
    checkpoint every ``save_freq`` steps, by default only at the end). ``policy``: the policy flags
    (``--policy.type=...`` and its options); ``extra_args`` e.g. ``--policy.generator=diffusion``."""
    data = Path(data)
    return [
        "lerobot-train", *policy, "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}", f"--output_dir={out}",
        f"--steps={steps}", f"--batch_size={batch_size}", f"--save_freq={save_freq or steps}",
        f"--log_freq={log_freq or max(1, steps // 20)}", "--num_workers=0", "--env_eval_freq=0",
        "--trackio.enable=false", f"--seed={seed}", *extra_args,
    ]


def lerobot_train(data: str | os.PathLike, out: str | os.PathLike, *, steps: int, batch_size: int, seed: int,
                  log: str | os.PathLike, threads: int, extra_args: Sequence[str] = (), echo: bool = False,
                  log_freq: int | None = None, save_freq: int | None = None,
                  policy: Sequence[str] = ("--policy.type=dmpo",)) -> tuple[float, Path]:
    """Run :func:`lerobot_train_command` (``lerobot-train --policy.type=dmpo`` unless ``policy`` says
    otherwise). Returns the wall time in seconds and the ``pretrained_model/`` folder of the last checkpoint."""
    cmd = lerobot_train_command(data, out, steps=steps, batch_size=batch_size, seed=seed, policy=policy,
                                extra_args=extra_args, log_freq=log_freq, save_freq=save_freq)
    seconds = run_logged(cmd, log, threads=threads, echo=echo)
    return seconds, Path(out) / "checkpoints" / "last" / "pretrained_model"


def lerobot_eval(ckpt: str | os.PathLike, *, suite: str, task: str, n_episodes: int, seed: int,
                 out: str | os.PathLike, log: str | os.PathLike, threads: int, echo: bool = False,
                 extra_args: list[str] = ()) -> dict:
    """Run ``lerobot-eval`` on a checkpoint (CPU, one env; ``extra_args`` e.g.
    ``--policy.num_inference_steps=4``) and return :func:`read_eval_info` plus ``seconds``."""
    seconds = run_logged([
        "lerobot-eval", f"--policy.path={ckpt}", f"--env.type={suite}", f"--env.task={task}",
        f"--eval.n_episodes={n_episodes}", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}",
        f"--seed={seed}", *extra_args,
    ], log, threads=threads, echo=echo)
    info = read_eval_info(Path(out))
    info["seconds"] = seconds
    return info
