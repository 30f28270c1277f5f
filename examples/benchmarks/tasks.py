#!/usr/bin/env python
"""Task benchmark: success rate, return, chunk latency and training cost of DMPO vs LeRobot diffusion.

One command, on ManiSkill3 ``PickCube-v1`` and gymnasium-robotics ``FetchPickAndPlace-v4``
(state observations), with the *same* demonstrations and the *same* training budget (steps x batch)
for every method:

1. ``dmpo``        DMPO one-step, dispersive loss on (the ``dmpo`` defaults + ``dispersive_variant=infonce_l2``).
2. ``dmpo_nodisp`` DMPO one-step without it (``--policy.dispersive_variant=none``).
3. ``dmpo_4step``  the checkpoint of (1) evaluated with ``--policy.num_inference_steps=4``
                   (no extra training).
4. ``diffusion``   LeRobot's built-in ``diffusion`` policy with a smaller UNet
                   (``down_dims=[64,128,256]``) and Diffusion Policy's low-dimensional chunking
                   (2 observation frames, horizon 16, 8 executed actions), trained with the usual
                   100-step DDPM noising and evaluated with DDIM-10.

Pipeline (every stage is a real CLI of this package or of LeRobot, run as a subprocess):
``dmpo-record`` (scripted experts, only successful episodes) -> ``lerobot-train`` -> ``lerobot-eval``
(>= 50 episodes, the same env seeds for every method), then the latency of one action chunk of every
method is measured in this process, side by side on the same observation with pinned threads. Writes
``results.json``, ``results.md`` and ``success_<task>.png`` under ``--out`` and prints the table.

Re-running with the same ``--out`` re-uses recorded datasets, trained checkpoints and finished
evaluations (a crashed run resumes; a different budget trains into new folders).

How the state-only data reaches LeRobot's ``diffusion``: that policy needs ``observation.state``
*and* an image or ``observation.environment_state`` (``DiffusionConfig.validate_features``, and its
model reads ``robot_state_feature`` unconditionally). Renaming cannot help (a rename moves a key, the
policy needs two), so the state vector is given twice:

* training data: LeRobot's own ``lerobot.datasets.dataset_tools.add_features`` copies the recorded
  dataset and adds ``observation.environment_state`` = ``observation.state``, then
  ``recompute_stats``; ``--policy.normalization_mapping`` adds ``ENV: MIN_MAX`` (LeRobot's diffusion
  mapping has no ENV entry and would feed it raw);
* evaluation: ``lerobot-eval`` with the plugin's ``--env.state_as_env_state=true``, whose env also
  returns ``environment_state`` (a copy of ``agent_pos``), which LeRobot maps to
  ``observation.environment_state``.

Run (the defaults took 33 minutes on 2 shared CPU cores, where LeRobotDataset loading, ~5 ms per sample,
is most of a training step; see ``--help``)::

    .venv/bin/python examples/benchmarks/tasks.py
    .venv/bin/python examples/benchmarks/tasks.py --quick        # smoke run, a few minutes
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from lerobot_dmpo import reporting

HERE = Path(__file__).resolve().parent
DEFAULT_TASKS = ("PickCube-v1", "FetchPickAndPlace-v4")
DIFFUSION_DOWN_DIMS = (64, 128, 256)
# Diffusion Policy's chunking for low-dimensional tasks (2 observation frames, 16 predicted actions, 8
# executed); LeRobot's UNet also needs the horizon to be a multiple of 2 ** len(down_dims).
DIFFUSION_SHAPE = {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8}
DIFFUSION_EVAL_STEPS = 10  # DDIM steps at evaluation
DMPO_FEW_STEPS = 4
REUSED: list[str] = []  # stages found finished in --out


# -- methods -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchMethod:
    key: str
    label: str  # table row
    short: str  # bar-chart label
    run: str  # which training run (train_flags) provides the checkpoint
    nfe: int  # network evaluations per action chunk
    eval_args: tuple[str, ...] = ()  # extra lerobot-eval flags
    env_state: bool = False  # evaluate with --env.state_as_env_state=true (state also as environment_state)


METHODS: dict[str, BenchMethod] = {m.key: m for m in (
    BenchMethod("dmpo", "DMPO one-step + dispersive", "DMPO-1", "dmpo", 1),
    BenchMethod("dmpo_nodisp", "DMPO one-step, no dispersive", "DMPO-1\nno disp.", "dmpo_nodisp", 1),
    BenchMethod("dmpo_4step", f"DMPO {DMPO_FEW_STEPS}-step (ckpt of one-step + disp.)", f"DMPO-{DMPO_FEW_STEPS}",
                "dmpo", DMPO_FEW_STEPS, (f"--policy.num_inference_steps={DMPO_FEW_STEPS}",)),
    BenchMethod("diffusion", f"LeRobot diffusion, UNet {list(DIFFUSION_DOWN_DIMS)}, DDIM-{DIFFUSION_EVAL_STEPS}",
                f"Diffusion\nDDIM-{DIFFUSION_EVAL_STEPS}", "diffusion", DIFFUSION_EVAL_STEPS, env_state=True),
)}


def dmpo_shape() -> dict[str, int]:
    """horizon / n_action_steps / n_obs_steps of the ``dmpo`` default config (shared with diffusion)."""
    from lerobot_dmpo.configuration_dmpo import DMPOConfig

    f = DMPOConfig.__dataclass_fields__
    return {k: f[k].default for k in ("horizon", "n_action_steps", "n_obs_steps")}


def train_flags(run: str) -> list[str]:
    """``lerobot-train`` policy flags of one training run (everything but data / budget / output)."""
    if run == "dmpo":  # the paper's DMPO: the dispersive term on (the package default has it off)
        return ["--policy.type=dmpo", "--policy.dispersive_variant=infonce_l2"]
    if run == "dmpo_nodisp":
        return ["--policy.type=dmpo", "--policy.dispersive_variant=none"]
    if run == "diffusion":
        s = DIFFUSION_SHAPE
        norm = {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"}
        return [
            "--policy.type=diffusion",
            f"--policy.down_dims=[{','.join(map(str, DIFFUSION_DOWN_DIMS))}]",
            f"--policy.horizon={s['horizon']}", f"--policy.n_action_steps={s['n_action_steps']}",
            f"--policy.n_obs_steps={s['n_obs_steps']}",
            f"--policy.drop_n_last_frames={s['horizon'] - s['n_action_steps'] - s['n_obs_steps'] + 1}",
            # Training noising is the same for DDPM and DDIM (100 train timesteps, squaredcos beta
            # schedule); DDIM here only sets the sampler the checkpoint uses at evaluation.
            "--policy.noise_scheduler_type=DDIM", f"--policy.num_inference_steps={DIFFUSION_EVAL_STEPS}",
            "--policy.normalization_mapping=" + json.dumps(norm, separators=(",", ":")),
            # Same LR warm-up as dmpo (LeRobot's diffusion default is 500 steps, a large share of a
            # short CPU budget); the rest of LeRobot's optimiser preset (Adam, lr 1e-4, cosine) is kept.
            "--policy.scheduler_warmup_steps=100",
        ]
    raise KeyError(run)


# -- arguments -----------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="tasks (dmpo-record --list-tasks)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS), help="methods to run")
    p.add_argument("--episodes", type=int, default=None, help="expert demonstrations per task [100; --quick 4]")
    p.add_argument("--steps", type=int, default=None, help="lerobot-train steps, every method [1200; --quick 20]")
    p.add_argument("--batch-size", type=int, default=None, help="lerobot-train batch size, every method [32; --quick 8]")
    p.add_argument("--eval-episodes", type=int, default=None, help="lerobot-eval episodes per method [50; --quick 2]")
    p.add_argument("--latency-repeats", type=int, default=None,
                   help="timed chunks per DMPO method (diffusion: a fifth) [300; --quick 10]")
    p.add_argument("--out", type=Path, default=None, help="output folder [outputs/bench_tasks; --quick outputs/bench_tasks_quick]")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads: OMP_NUM_THREADS of every subprocess and torch.set_num_threads for the latency")
    p.add_argument("--jobs", type=int, default=2,
                   help="training/eval chains run in parallel (each single-threaded); >1 inflates the wall times")
    p.add_argument("--seed", type=int, default=0, help="recording and training seed (eval seed: --eval-seed)")
    p.add_argument("--eval-seed", type=int, default=None,
                   help="lerobot-eval --seed, the same env seeds for every method [seed + 1,000,000: disjoint from "
                        "the recording's seed + i]")
    p.add_argument("--quick", action="store_true", help="tiny smoke sizes (numbers mean nothing)")
    args = p.parse_args(argv)
    defaults = {"episodes": (100, 4), "steps": (1200, 20), "batch_size": (32, 8), "eval_episodes": (50, 2),
                "latency_repeats": (300, 10)}
    for name, (full, quick) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    if args.out is None:
        args.out = Path("outputs/bench_tasks_quick" if args.quick else "outputs/bench_tasks")
    if args.eval_seed is None:
        args.eval_seed = reporting.held_out_seed(args.seed)
    elif args.eval_seed <= args.seed + args.episodes and args.eval_seed + args.eval_episodes > args.seed:
        p.error(f"--eval-seed {args.eval_seed} overlaps the recording's env seeds {args.seed}-"
                f"{args.seed + args.episodes - 1}: the evaluation would not be held out")
    for name in ("episodes", "steps", "batch_size", "eval_episodes", "latency_repeats", "threads", "jobs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.eval_episodes < 50 and not args.quick:
        print(f"note: --eval-episodes {args.eval_episodes} < 50: confidence intervals will be wide", file=sys.stderr)
    from lerobot_dmpo.envs import get_task

    for t in args.tasks:
        try:
            get_task(t)
        except ValueError as e:
            p.error(str(e))
    args.methods = [m for m in METHODS if m in args.methods]  # canonical order
    return args


# -- subprocesses --------------------------------------------------------------------------------


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# -- stages --------------------------------------------------------------------------------------


def ensure_dataset(task: str, args) -> tuple[Path, dict]:
    """The recorded demonstrations of ``task`` (recorded now unless already in ``--out``)."""
    root = args.out / "data" / task
    sidecar = root / "meta" / "dmpo_record.json"
    if not root.exists():
        say(f"{task}: recording {args.episodes} expert episodes")
        reporting.run_logged(["dmpo-record", f"--task={task}", f"--root={root}", f"--n_episodes={args.episodes}",
                              f"--seed={args.seed}", "--only_success=true", "--progress=false"],
                             args.out / "logs" / f"record_{task}.log", threads=args.threads, verbose=False)
    info = json.loads(sidecar.read_text())  # dmpo-record renames into place only once complete
    if info.get("n_episodes_attempted") != args.episodes or info.get("seed") != args.seed:
        raise SystemExit(f"{root} holds {info.get('n_episodes_attempted')} episodes recorded with seed "
                         f"{info.get('seed')}, not --episodes {args.episodes} --seed {args.seed}: use another "
                         "--out or delete that folder")
    return root, info


def ensure_env_state_dataset(task: str, src_root: Path, args) -> Path:
    """Copy of the dataset with ``observation.environment_state`` = ``observation.state`` (for diffusion)."""
    dst = args.out / "data" / f"{task}-envstate"
    if (dst / "meta" / "info.json").exists():
        return dst
    import numpy as np
    from lerobot.datasets.dataset_tools import add_features, recompute_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    say(f"{task}: adding observation.environment_state (= observation.state) for LeRobot diffusion")
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    src = LeRobotDataset(f"local/{task}", root=src_root)
    state = np.asarray(src.hf_dataset.with_format("numpy")["observation.state"], dtype=np.float32)
    info = dict(src.meta.features["observation.state"])
    new = add_features(src, {"observation.environment_state": (state, info)}, output_dir=tmp,
                       repo_id=f"local/{task}-envstate")
    recompute_stats(new)  # add_features leaves the new feature without stats
    shutil.copy(src_root / "meta" / "dmpo_record.json", tmp / "meta" / "dmpo_record.json")
    tmp.rename(dst)
    return dst


def budget_tag(args) -> str:
    return f"e{args.episodes}_s{args.steps}_b{args.batch_size}_seed{args.seed}"


def train(task: str, run: str, data_root: Path, args) -> dict:
    """``lerobot-train`` one run (skipped when its finished checkpoint is in ``--out``)."""
    from lerobot_dmpo.reporting import parse_train_log

    out_dir = args.out / "train" / budget_tag(args) / task / run
    done = out_dir / "bench_done.json"
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    if done.exists() and ckpt.exists():
        say(f"{task}/{run}: re-using trained checkpoint {ckpt}")
        REUSED.append(f"train {task}/{run}")
        return json.loads(done.read_text())
    if out_dir.exists():
        shutil.rmtree(out_dir)  # a crashed run: lerobot-train refuses an existing output_dir
    say(f"{task}/{run}: lerobot-train {args.steps} steps x batch {args.batch_size}")
    log = args.out / "logs" / budget_tag(args) / f"train_{task}_{run}.log"
    cmd = reporting.lerobot_train_command(data_root, out_dir, steps=args.steps, batch_size=args.batch_size,
                                          seed=args.seed, policy=train_flags(run))
    wall = reporting.run_logged(cmd, log, threads=args.threads, verbose=False)
    rows = parse_train_log(log.read_text(errors="replace"))
    result = {"task": task, "run": run, "checkpoint": str(ckpt), "train_wall_s": wall, "steps": args.steps,
              "batch_size": args.batch_size, "command": cmd, "log": str(log), "train_log": rows,
              "updt_s_median": _median([r["updt_s"] for r in rows if "updt_s" in r]),
              "data_s_median": _median([r["data_s"] for r in rows if "data_s" in r]),
              "params": _count_params_from_log(log)}
    done.write_text(json.dumps(result, indent=1))
    say(f"{task}/{run}: trained in {wall:.0f} s")
    return result


def evaluate(task: str, method: BenchMethod, ckpt: str, args) -> dict:
    """``lerobot-eval`` one method (skipped when its ``eval_info.json`` is in ``--out``)."""
    from lerobot_dmpo.envs import get_task
    from lerobot_dmpo.reporting import read_eval_info

    out_dir = args.out / "eval" / budget_tag(args) / f"n{args.eval_episodes}_seed{args.eval_seed}" / task / method.key
    meta_file = out_dir / "bench_eval.json"
    if (out_dir / "eval_info.json").exists() and meta_file.exists():
        say(f"{task}/{method.key}: re-using evaluation {out_dir}")
        REUSED.append(f"eval {task}/{method.key}")
        return {**json.loads(meta_file.read_text()), **read_eval_info(out_dir)}
    if out_dir.exists():
        shutil.rmtree(out_dir)
    suite = get_task(task).suite
    cmd = ["lerobot-eval", f"--policy.path={ckpt}", f"--env.type={suite}", f"--env.task={task}",
           f"--eval.n_episodes={args.eval_episodes}", "--eval.batch_size=1", "--policy.device=cpu",
           f"--output_dir={out_dir}", f"--seed={args.eval_seed}", "--env.render_mode=null",
           *(["--env.state_as_env_state=true"] if method.env_state else []), *method.eval_args]
    say(f"{task}/{method.key}: lerobot-eval {args.eval_episodes} episodes")
    wall = reporting.run_logged(cmd, args.out / "logs" / budget_tag(args) / f"eval_{task}_{method.key}.log",
                                threads=args.threads, verbose=False)
    meta = {"eval_wall_s": wall, "eval_command": cmd}
    meta_file.write_text(json.dumps(meta, indent=1))
    res = {**meta, **read_eval_info(out_dir)}
    say(f"{task}/{method.key}: success {res['success_rate']:.0%} over {res['n_episodes']} episodes ({wall:.0f} s)")
    return res


def _median(xs: list[float]) -> float | None:
    import statistics

    return statistics.median(xs) if xs else None


def _count_params_from_log(log: Path) -> int | None:
    import re

    m = re.search(r"num_learnable_params=(\d+)", log.read_text(errors="replace"))
    return int(m.group(1)) if m else None


# -- latency (in this process) -------------------------------------------------------------------


def measure_latency(task: str, data_root: Path, ckpts: dict[str, str], methods: list[BenchMethod], args) -> dict:
    """Median ms of ``predict_action_chunk`` (batch 1) of every method on the same observation.

    All policies are loaded in this process and interleaved (``latency.run_interleaved``: rotating
    order, several rounds) so load from other processes hits every method alike.
    """
    import torch
    from latency import Method, run_interleaved  # examples/benchmarks/latency.py
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    ds = LeRobotDataset(f"local/{task}", root=data_root)
    state = ds[len(ds) // 2]["observation.state"]  # one real observation, mid-dataset
    lat_methods = []
    for m in methods:
        ckpt = ckpts[m.run]
        cfg = PreTrainedConfig.from_pretrained(ckpt)
        if m.key == "dmpo_4step":
            cfg.num_inference_steps = DMPO_FEW_STEPS  # what --policy.num_inference_steps does in lerobot-eval
        cfg.device = "cpu"
        policy = get_policy_class(cfg.type).from_pretrained(ckpt, config=cfg).eval()
        pre, _ = make_pre_post_processors(cfg, pretrained_path=ckpt,
                                          preprocessor_overrides={"device_processor": {"device": "cpu"}})
        raw = {"observation.state": state.clone()}
        if m.env_state:
            raw["observation.environment_state"] = state.clone()
        batch = pre(raw)
        # (B, n_obs_steps, D): the history axis the policies' queues would add in select_action.
        batch = {k: v.unsqueeze(1) if k.startswith("observation.") and v.ndim == 2 else v for k, v in batch.items()}
        policy.reset()
        n = args.latency_repeats if m.nfe <= DMPO_FEW_STEPS else max(3, args.latency_repeats // 5)
        # Weights that act: DMPO's EMA copy (not the training copy next to it), the whole diffusion policy.
        params = sum(p.numel() for p in getattr(policy, "inference_model", policy).parameters())
        lat_methods.append(Method(m.key, lambda policy=policy, batch=batch: policy.predict_action_chunk(batch),
                                  params, m.nfe, n, warmup=max(2, n // 20)))
    with torch.inference_mode():
        run_interleaved(lat_methods, rounds=5, desc=f"latency {task}", progress=False)
    return {lm.name: {**lm.stats(), "params": lm.params} for lm in lat_methods}


# -- report --------------------------------------------------------------------------------------


def fmt_s(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f} s"


def build_rows(args, datasets: dict, trains: dict, evals: dict, latency: dict) -> list[dict]:
    rows = []
    for task in args.tasks:
        for key in args.methods:
            m = METHODS[key]
            e = evals[(task, key)]
            tr = trains[(task, m.run)]
            lat = latency[task][key]
            rows.append({
                "task": task, "method": key, "label": m.label, "nfe": m.nfe,
                "success_rate": e["success_rate"], "ci95": list(e["ci95"]), "n_episodes": e["n_episodes"],
                "avg_sum_reward": e["avg_sum_reward"], "latency_ms_median": lat["median_ms"],
                "latency_ms_p90": lat["p90_ms"], "latency_n": lat["n"], "params": lat["params"],
                "train_run": m.run, "train_wall_s": tr["train_wall_s"], "reuses_checkpoint_of": (
                    "dmpo" if key == "dmpo_4step" else None),
                "updt_s_median": tr.get("updt_s_median"), "data_s_median": tr.get("data_s_median"),
                "eval_wall_s": e.get("eval_wall_s"), "checkpoint": tr["checkpoint"],
                "final_train_loss": (tr["train_log"][-1].get("loss") if tr.get("train_log") else None),
            })
    return rows


def markdown_table(rows: list[dict]) -> str:
    lines = ["| task | method | success | 95% CI | episodes | avg return | ms / chunk (median) | NFE | params | "
             "train wall | train s/step (update + data) |",
             "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lo, hi = r["ci95"]
        if r["reuses_checkpoint_of"]:
            wall, per_step = "0 (one-step ckpt)", "-"
        else:
            wall = fmt_s(r["train_wall_s"])
            u, d = r["updt_s_median"], r["data_s_median"]
            per_step = "-" if u is None or d is None else f"{u:.3f} + {d:.3f}"
        ret = r["avg_sum_reward"]
        lines.append(
            f"| {r['task']} | {r['label']} | {r['success_rate']:.0%} | [{lo:.0%}, {hi:.0%}] | {r['n_episodes']} | "
            f"{ret:.2f} | {r['latency_ms_median']:.2f} | {r['nfe']} | {r['params'] / 1e6:.2f}M | {wall} | "
            f"{per_step} |")
    return "\n".join(lines)


def write_report(args, rows: list[dict], datasets: dict, meta: dict) -> str:
    from lerobot_dmpo.reporting import plot_bars

    s = dmpo_shape()
    table = markdown_table(rows)
    for task in args.tasks:
        tr = [r for r in rows if r["task"] == task]
        plot_bars(args.out / f"success_{task}.png", [METHODS[r["method"]].short for r in tr],
                  [r["success_rate"] for r in tr], errors=[tuple(r["ci95"]) for r in tr], ylabel="success rate", ylim=(0, 1),
                  title=f"{task}: success over {tr[0]['n_episodes']} episodes (95% Wilson CI)")
    data_lines = [f"- {t}: {d['n_episodes_kept']} successful expert episodes of {d['n_episodes_attempted']} "
                  f"({d['n_frames']} frames; expert success {d['expert_success_rate']:.0%})"
                  for t, d in datasets.items()]
    diff_flags = " ".join(train_flags("diffusion"))
    md = "\n".join([
        "# DMPO task benchmark", "",
        f"- command: `{meta['command']}`",
        f"- budget, every method: {args.steps} lerobot-train steps x batch {args.batch_size} on the same "
        f"demonstrations (seed {args.seed}); lerobot-eval {args.eval_episodes} episodes per method, env seed "
        f"{args.eval_seed} (same initial states for every method), batch 1, CPU",
        f"- {meta['cpu']} ({meta['logical_cpus']} logical CPUs, shared), torch {meta['torch']}, lerobot "
        f"{meta['lerobot']}, {args.threads} torch thread(s) per process, {args.jobs} job(s) in parallel; "
        f"load average at start {meta['loadavg_start'][0]:.2f}",
        f"- total wall time {meta['wall_s'] / 60:.1f} min" + (" (stages re-used from an earlier run "
                                                               "do not count)" if meta.get("reused") else ""),
        "- demonstrations:", *[f"  {x}" for x in data_lines],
        "", table, "",
        "Methods:",
        "- **DMPO one-step + dispersive**: `lerobot-train --policy.type=dmpo --policy.dispersive_variant=infonce_l2` "
        f"(the default config with the paper's InfoNCE-L2 dispersive loss on the observation embedding, horizon {s['horizon']}, n_action_steps "
        f"{s['n_action_steps']}, n_obs_steps {s['n_obs_steps']}), sampled in one network evaluation.",
        "- **DMPO one-step, no dispersive**: the same with `--policy.dispersive_variant=none`.",
        f"- **DMPO {DMPO_FEW_STEPS}-step**: *the checkpoint of DMPO one-step + dispersive, no extra training*, "
        f"evaluated with `--policy.num_inference_steps={DMPO_FEW_STEPS}`.",
        f"- **LeRobot diffusion**: `lerobot-train {diff_flags}` (all other fields LeRobot's defaults: Adam "
        "lr 1e-4, cosine schedule, 100 DDPM training timesteps, epsilon prediction, FiLM UNet with kernel 5). "
        f"Evaluated with DDIM-{DIFFUSION_EVAL_STEPS} (the training noising is DDPM-100's; DDIM only changes the "
        "sampler). LeRobot's diffusion needs an image or `observation.environment_state` next to "
        "`observation.state`, so the state vector is given as both: in the training data via "
        "`lerobot.datasets.dataset_tools.add_features` + `recompute_stats`, in `lerobot-eval` via the plugin's "
        "`--env.state_as_env_state=true` (`environment_state` = a copy of `agent_pos`).",
        "",
        "Columns: success and 95% Wilson interval over the evaluation episodes; avg return = lerobot-eval's "
        "`avg_sum_reward`; ms / chunk = median of `predict_action_chunk` at batch 1 on one real observation of "
        "the dataset, all methods of a task loaded in one process and interleaved over 5 rounds with "
        f"{args.threads} torch thread(s) after the other stages finished (model only: processors excluded); "
        "train wall = the `lerobot-train` subprocess (start-up included); s/step = medians of lerobot-train's "
        "`updt_s` (forward + backward + optimiser) and `data_s` (LeRobotDataset loading, which dominates on "
        "this CPU); with `--jobs` > 1 stages run concurrently and share the cores, so wall times include that "
        "contention. Only comparisons within one run are meaningful on this shared machine.",
        "", *[f"![{t}](success_{t}.png)" for t in args.tasks], "",
    ])
    (args.out / "results.md").write_text(md)
    (args.out / "results.json").write_text(json.dumps(
        {"meta": meta, "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
         "datasets": datasets, "rows": rows}, indent=1, default=_json_default) + "\n")
    return table


def _json_default(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    raise TypeError(type(x))


# -- main ----------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    os.environ.update({k: v for k, v in reporting.cli_env(args.threads).items() if k != "PYTHONUNBUFFERED"})
    import torch

    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"command": " ".join([os.path.relpath(sys.executable) if not os.path.relpath(sys.executable).startswith("..")
                                 else sys.executable, *sys.argv]),
            "torch": torch.__version__, "lerobot": __import__("lerobot").__version__, "cpu": reporting.cpu_model(),
            "logical_cpus": os.cpu_count(), "loadavg_start": list(os.getloadavg()),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick}
    say(f"benchmark -> {args.out}  (tasks {args.tasks}, methods {args.methods}, budget {budget_tag(args)})")

    datasets, roots = {}, {}
    needed = {METHODS[m].run for m in args.methods}
    runs = [r for r in ("diffusion", "dmpo", "dmpo_nodisp") if r in needed]  # longest first
    for task in args.tasks:
        roots[task], datasets[task] = ensure_dataset(task, args)
        if "diffusion" in runs:
            roots[f"{task}-envstate"] = ensure_env_state_dataset(task, roots[task], args)

    trains: dict[tuple[str, str], dict] = {}
    evals: dict[tuple[str, str], dict] = {}

    def chain(task: str, run: str) -> None:
        data = roots[f"{task}-envstate"] if run == "diffusion" else roots[task]
        trains[(task, run)] = tr = train(task, run, data, args)
        for key in args.methods:
            if METHODS[key].run == run:
                evals[(task, key)] = evaluate(task, METHODS[key], tr["checkpoint"], args)

    jobs = [(task, run) for run in runs for task in args.tasks]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(chain, task, run) for task, run in jobs]
        errors = [f.exception() for f in futures]
    errors = [e for e in errors if e is not None]
    if errors:
        for e in errors:
            print(f"\nERROR: {e}", file=sys.stderr)
        return 1

    say("latency: all methods of a task side by side in this process")
    latency = {}
    for task in args.tasks:
        ckpts = {run: trains[(task, run)]["checkpoint"] for run in runs}
        latency[task] = measure_latency(task, roots[task], ckpts, [METHODS[m] for m in args.methods], args)

    meta["loadavg_end"] = list(os.getloadavg())
    meta["wall_s"] = time.perf_counter() - t_start
    meta["reused"] = REUSED
    rows = build_rows(args, datasets, trains, evals, latency)
    table = write_report(args, rows, datasets, meta)
    print("\n" + table + "\n", flush=True)
    say(f"total wall time {meta['wall_s'] / 60:.1f} min; wrote {args.out / 'results.md'}, results.json, "
        f"success_<task>.png")
    return 0


if __name__ == "__main__":
    sys.exit(main(parse_args()))
