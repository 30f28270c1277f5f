"""The main job: a small end-to-end DMPO run with local data and real components.

1. ``dmpo-record``   scripted-expert demonstrations -> a LeRobotDataset on disk
2. ``lerobot-train`` behaviour cloning of ``--policy.type=dmpo`` (MeanFlow; its dispersive term is off by default)
3. ``lerobot-eval``  success rate of the BC checkpoint in the simulator
4. ``dmpo-finetune`` PPO fine-tuning of that checkpoint with TorchRL (Collector + GAE + DMPOLoss)
5. ``lerobot-eval``  success rate of the fine-tuned checkpoint
6. a report folder: ``report.md`` + PNG plots (training loss, success rates, latency)

Run ``make demo`` (defaults: under ~15 minutes on 2 CPU cores) or
``.venv/bin/python examples/demo.py --help`` for bigger runs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass
class Args:
    """Sizes of the demo run (defaults fit ~15 minutes on a 2-core CPU machine)."""

    task: str = "FetchPickAndPlace-v4"  # any task of `dmpo-record --list-tasks`
    episodes: int = 50  # expert demonstrations recorded (few, so that BC is clearly imperfect)
    bc_steps: int = 1000  # lerobot-train steps (data loading dominates a step on CPU)
    batch_size: int = 64
    eval_episodes: int = 50  # lerobot-eval episodes per checkpoint
    ppo_frames: int = 163840  # environment steps of PPO fine-tuning (0: skip the stage)
    # extra dmpo-finetune options (see `dmpo-finetune --help`; its defaults are the settings of
    # examples/benchmarks/finetune_evidence.py): no BC regulariser, an evaluation every 16 iterations
    ppo_args: str = "--env_steps_per_batch=2048 --bc_coeff=0.0 --eval_every=16"
    out: str = "outputs/demo"
    seed: int = 0
    threads: int = 1  # torch threads per process (more than 1 thrashes when processes overlap)
    overwrite: bool = False


def _parse() -> Args:
    defaults = Args()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, value in asdict(defaults).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            p.add_argument(flag, action="store_true", help=f"(default: {value})")
        else:
            p.add_argument(flag, type=type(value), default=value, help=f"(default: {value})")
    return Args(**vars(p.parse_args()))


def _suite(task: str) -> str:
    from lerobot_dmpo.envs import get_task

    return get_task(task).suite


def run(cmd: list[str], log: Path, threads: int) -> str:
    """Run a CLI of the venv, streaming its output to the console and to ``log``; returns the output."""
    from lerobot_dmpo.reporting import run_logged

    run_logged(cmd, log, threads=threads, echo=True)
    return log.read_text(errors="replace")


def lerobot_eval(ckpt: Path, args: Args, out: Path, log: Path, data: Path) -> dict:
    """``lerobot-eval`` on env seeds disjoint from the recording's (checked from both output files)."""
    from lerobot_dmpo import reporting

    info = reporting.lerobot_eval(ckpt, suite=_suite(args.task), task=args.task, n_episodes=args.eval_episodes,
                                  seed=reporting.held_out_seed(args.seed), out=out, log=log, threads=args.threads,
                                  echo=True)
    info["seeds"] = reporting.check_held_out(data, out)
    return info


def measure_latency(ckpt: Path, threads: int, repeats: int = 50) -> dict[str, float]:
    """Median ms per action chunk of the trained policy with 1 and with 10 sampling steps."""
    import statistics

    import torch

    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    torch.set_num_threads(threads)
    policy = DMPOPolicy.from_pretrained(ckpt).eval()
    obs = {k: torch.zeros(1, *ft.shape) for k, ft in policy.config.input_features.items()}
    prepared = policy.prepare_observation(obs)
    result = {}
    for steps in (1, 10):
        times = []
        with torch.inference_mode():
            for i in range(repeats + 5):
                t0 = time.perf_counter()
                policy.inference_model.generate_actions(prepared, num_steps=steps)
                if i >= 5:
                    times.append((time.perf_counter() - t0) * 1e3)
        result[f"{steps}-step"] = statistics.median(times)
    return result


def _seed_lines(evals: dict[str, dict]) -> list[str]:
    lines = []
    for name, e in evals.items():
        s = e["seeds"]
        lines.append(f"- {name}: env seeds {s['eval_seeds'][0]}-{s['eval_seeds'][1]}, held out from the "
                     f"demonstrations' seeds {s['recorded_seeds'][0]}-{s['recorded_seeds'][1]} (checked).")
    return lines


def write_report(out: Path, args: Args, train_rows: list[dict], evals: dict[str, dict], latency: dict,
                 durations: dict[str, float], record_info: dict) -> Path:
    from lerobot_dmpo.reporting import plot_bars, plot_curves

    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    steps = [r["step"] for r in train_rows]
    series = {k: (steps, [r[k] for r in train_rows]) for k in ("meanflow_loss", "fm_loss") if train_rows and k in train_rows[0]}
    plot_curves(plots / "bc_loss.png", series, xlabel="lerobot-train step", ylabel="loss", title="BC training loss",
                logy=True)
    names = list(evals)
    plot_bars(plots / "success.png", names, [evals[n]["success_rate"] for n in names], ylabel="success rate",
              title=f"{args.task}: success over {args.eval_episodes} episodes (95% CI)",
              errors=[evals[n]["ci95"] for n in names], ylim=(0, 1.05))
    ppo_curve = out / "ppo" / "curve.png"
    if ppo_curve.exists():
        shutil.copy(ppo_curve, plots / "ppo_curve.png")
    plot_bars(plots / "latency.png", list(latency), list(latency.values()), ylabel="ms per action chunk",
              title=f"DMPO chunk latency ({args.threads} threads)")

    lines = [
        f"# DMPO demo report: {args.task}", "",
        f"Run on {time.strftime('%Y-%m-%d %H:%M')} with `examples/demo.py` and arguments:", "",
        "```", json.dumps(asdict(args), indent=2), "```", "",
        "## Demonstrations", "",
        f"{record_info.get('n_episodes_kept', '?')} episodes ({record_info.get('n_frames', '?')} frames) kept of "
        f"{args.episodes} recorded; expert success rate {record_info.get('expert_success_rate', float('nan')):.1%} "
        f"(per strategy: {record_info.get('expert_success_rate_per_strategy', {})}).", "",
        "## Success rates (lerobot-eval)", "",
        *_seed_lines(evals), "",
        "| checkpoint | success | 95% CI | episodes | avg return |", "|---|---|---|---|---|",
    ]
    for name, e in evals.items():
        lo, hi = e["ci95"]
        lines.append(f"| {name} | {e['success_rate']:.1%} | [{lo:.1%}, {hi:.1%}] | {e['n_episodes']} | "
                     f"{e['avg_sum_reward']:.3f} |")
    lines += ["", "![success](plots/success.png)", ""]
    if (plots / "ppo_curve.png").exists():
        lines += ["## PPO fine-tuning (dmpo-finetune)", "", "![ppo](plots/ppo_curve.png)", ""]
    lines += ["## BC training", ""]
    if train_rows:
        lines.append(f"MeanFlow loss {train_rows[0].get('meanflow_loss', float('nan')):.3f} at step "
                     f"{int(train_rows[0]['step'])} -> {train_rows[-1].get('meanflow_loss', float('nan')):.3f} at step "
                     f"{int(train_rows[-1]['step'])}.")
    lines += ["", "![loss](plots/bc_loss.png)", "", "## Latency (BC checkpoint, batch 1)", "",
              "| sampler | ms / chunk |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in latency.items()]
    lines += ["", "![latency](plots/latency.png)", "", "## Wall time per stage", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in durations.items()]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(
        {"args": asdict(args), "evals": evals, "latency_ms": latency, "durations_s": durations,
         "record": record_info}, indent=2, default=str))
    return report


def main() -> None:
    args = _parse()
    from lerobot_dmpo.reporting import prepare_output_dir

    out = prepare_output_dir(args.out, args.overwrite)
    suite = _suite(args.task)  # fails early with the list of tasks if the name is unknown
    durations: dict[str, float] = {}
    threads = args.threads

    t0 = time.time()
    data = out / "data"
    run(["dmpo-record", f"--task={args.task}", f"--root={data}", f"--n_episodes={args.episodes}",
         f"--seed={args.seed}", "--only_success=true"], out / "logs" / "record.log", threads)
    record_info = {}
    meta = data / "meta" / "dmpo_record.json"
    if meta.exists():
        record_info = json.loads(meta.read_text())
    durations["record demos"] = time.time() - t0

    t0 = time.time()
    bc_dir = out / "bc"
    from lerobot_dmpo.reporting import lerobot_train, parse_train_log

    _, bc_ckpt = lerobot_train(data, bc_dir, steps=args.bc_steps, batch_size=args.batch_size, seed=args.seed,
                               log=out / "logs" / "bc_train.log", threads=threads, echo=True, log_freq=100)
    train_rows = parse_train_log((out / "logs" / "bc_train.log").read_text(errors="replace"))
    durations["BC (lerobot-train)"] = time.time() - t0

    evals = {}
    t0 = time.time()
    evals["BC (one-step)"] = lerobot_eval(bc_ckpt, args, out / "eval_bc", out / "logs" / "eval_bc.log", data)
    durations["eval BC"] = time.time() - t0

    if args.ppo_frames > 0:
        t0 = time.time()
        ppo_dir = out / "ppo"
        run(["dmpo-finetune", f"--checkpoint={bc_ckpt}", f"--task={args.task}", f"--output_dir={ppo_dir}",
             f"--total_env_steps={args.ppo_frames}", f"--seed={args.seed}", f"--eval_episodes={args.eval_episodes}",
             *args.ppo_args.split()],
            out / "logs" / "ppo.log", threads)
        durations["PPO (dmpo-finetune)"] = time.time() - t0
        t0 = time.time()
        evals["BC + PPO"] = lerobot_eval(ppo_dir / "checkpoints" / "last" / "pretrained_model", args, out / "eval_ppo",
                                         out / "logs" / "eval_ppo.log", data)
        durations["eval PPO"] = time.time() - t0

    latency = measure_latency(bc_ckpt, args.threads)
    report = write_report(out, args, train_rows, evals, latency, durations, record_info)
    print(f"\nsuite={suite} task={args.task}")
    for name, e in evals.items():
        print(f"  {name:16s} success {e['success_rate']:.1%}  (95% CI {e['ci95'][0]:.1%}-{e['ci95'][1]:.1%})")
    print(f"report: {report}")


if __name__ == "__main__":
    main()
