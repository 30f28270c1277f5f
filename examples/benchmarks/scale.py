"""Throughput past one process: BC samples per second with 1 and 2 data-parallel processes, and
fine-tuning env steps per second with TorchRL's single collector and a 2-worker ``MultiSyncCollector``.

BC: ``lerobot-train --policy.type=dmpo`` at batch ``2 B`` in one process, then
``torchrun --standalone --nproc-per-node=2 lerobot-train ... --batch_size=B`` (the same global batch of
``2 B`` samples per step, gloo on CPU), one after the other on the same recorded demonstrations;
samples per second = the median of LeRobot's logged ``smp/s`` over the logged steps after the first.

PPO: ``dmpo-finetune`` from a short BC checkpoint with ``--collector=single`` and with
``--collector=multi_sync --collector_workers=2`` (the same total envs, split across the workers),
one after the other; env steps per second = the median of the metrics' per-iteration ``fps`` (env
steps executed per second of collection + update) over the iterations after the first.

Writes ``scale.json`` / ``scale.md`` under ``--out`` and prints the table with the ratios. Nothing else
should run on the machine while it measures.

    .venv/bin/python examples/benchmarks/scale.py --out outputs/benchmarks/scale
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from pathlib import Path

from lerobot_dmpo import reporting

TASK, SUITE = "FetchPickAndPlace-v4", "gymnasium_robotics"


def _median_after_first(values: list[float]) -> float:
    rest = values[1:] if len(values) > 1 else values
    return float(statistics.median(rest))


def bc_throughput(args, data: Path, out: Path) -> dict:
    venv_bin = Path(sys.executable).parent
    rows = {}
    for procs in (1, 2):
        run = out / f"bc_{procs}proc"
        log = out / "logs" / f"bc_{procs}proc.log"
        batch = args.global_batch // procs
        common = [
            "--policy.type=dmpo", "--policy.device=cpu", "--policy.push_to_hub=false",
            f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}", f"--output_dir={run}",
            f"--steps={args.bc_steps}", f"--batch_size={batch}", f"--save_freq={args.bc_steps}",
            f"--log_freq={max(1, args.bc_steps // 10)}", "--num_workers=0", "--env_eval_freq=0",
            "--trackio.enable=false", "--seed=0",
        ]
        if run.exists():
            shutil.rmtree(run)
        cmd = (["lerobot-train", *common] if procs == 1 else
               ["torchrun", "--standalone", f"--nproc-per-node={procs}", str(venv_bin / "lerobot-train"), *common])
        wall = reporting.run_logged(cmd, log, threads=1)
        text = log.read_text(errors="replace")
        logged = [r["smp/s"] for r in reporting.parse_train_log(text) if "smp/s" in r]
        rows[procs] = {"processes": procs, "batch_per_process": batch, "global_batch": batch * procs,
                       "steps": args.bc_steps, "samples_per_s": _median_after_first(logged),
                       "logged_samples_per_s": logged, "wall_s": wall, "cpu_s": reporting.cpu_seconds(text)}
    return rows


def ppo_throughput(args, ckpt: Path, out: Path) -> dict:
    rows = {}
    for name, flags in (("single", ["--collector=single"]),
                        ("multi_sync x2", ["--collector=multi_sync", "--collector_workers=2",
                                           f"--collector_start_method={args.start_method}"])):
        run = out / f"ppo_{name.replace(' ', '_')}"
        if run.exists():
            shutil.rmtree(run)
        log = out / "logs" / f"ppo_{name.replace(' ', '_')}.log"
        wall = reporting.run_logged([
            "dmpo-finetune", f"--checkpoint={ckpt}", f"--task={TASK}", f"--output_dir={run}",
            f"--num_envs={args.num_envs}", f"--env_steps_per_batch={args.env_steps_per_batch}",
            f"--total_env_steps={args.env_steps_per_batch * args.ppo_iterations}", "--eval_every=0",
            "--eval_episodes=1", "--save_every=0", "--progress=false", "--critic_warmup_iters=1", *flags,
        ], log, threads=1)
        metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
        fps = [m["fps"] for m in metrics if "fps" in m]
        rows[name] = {"collector": name, "num_envs": args.num_envs, "iterations": len(fps),
                      "env_steps": metrics[-1]["env_steps"], "env_steps_per_s": _median_after_first(fps),
                      "fps_per_iteration": fps, "wall_s": wall, "cpu_s": reporting.cpu_seconds(log.read_text())}
    return rows


def write(out: Path, args, bc: dict, ppo: dict) -> None:
    res = {"task": TASK, "cpu": reporting.cpu_model(), "bc": bc, "ppo": ppo, "args": vars(args)}
    (out / "scale.json").write_text(json.dumps(res, indent=2, default=str))
    b1, b2 = bc[1], bc[2]
    p1, p2 = ppo["single"], ppo["multi_sync x2"]
    lines = [
        f"# Throughput with 1 and 2 processes on {TASK} ({reporting.cpu_model()}, one torch thread per process)", "",
        f"BC: `lerobot-train --policy.type=dmpo`, global batch {args.global_batch}, {args.bc_steps} steps per run "
        "(median of the logged `smp/s` after the first log line).", "",
        "| BC | processes | batch per process | samples / s | wall | CPU |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in (b1, b2):
        lines.append(f"| {'lerobot-train' if r['processes'] == 1 else 'torchrun + lerobot-train'} | {r['processes']} | "
                     f"{r['batch_per_process']} | {r['samples_per_s']:.0f} | {r['wall_s']:.0f} s | "
                     f"{(r['cpu_s'] or 0):.0f} s |")
    lines += ["", f"Ratio 2 / 1 processes: **{b2['samples_per_s'] / b1['samples_per_s']:.2f}x** samples per second.", "",
              f"PPO: `dmpo-finetune`, {args.num_envs} envs in total, {args.env_steps_per_batch} env steps per iteration, "
              f"{args.ppo_iterations} iterations (median per-iteration env steps / s after the first; collection + "
              "update, evaluations excluded).", "",
              "| collector | worker processes | envs per process | env steps / s | wall (start-up included) |",
              "|---|---:|---:|---:|---:|"]
    for r, workers in ((p1, 0), (p2, 2)):
        per = args.num_envs // max(1, workers)
        lines.append(f"| {r['collector']} | {workers or '- (in the trainer)'} | {per} | {r['env_steps_per_s']:.0f} | "
                     f"{r['wall_s']:.0f} s |")
    lines += ["", f"Ratio multi_sync x2 / single: **{p2['env_steps_per_s'] / p1['env_steps_per_s']:.2f}x** env steps per second."]
    (out / "scale.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="outputs/benchmarks/scale")
    p.add_argument("--data", default="", help="a recorded dataset to reuse (default: record --demos)")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--global-batch", type=int, default=64)
    p.add_argument("--bc-steps", type=int, default=300)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--env-steps-per-batch", type=int, default=2048)
    p.add_argument("--ppo-iterations", type=int, default=5)
    p.add_argument("--start-method", default="fork", choices=("fork", "spawn", "forkserver"))
    args = p.parse_args()
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    data = Path(args.data).resolve() if args.data else out / "data"
    if not data.exists():
        reporting.run_logged(["dmpo-record", f"--task={TASK}", f"--root={data}", f"--n_episodes={args.demos}",
                              "--seed=0", "--only_success=true"], out / "logs" / "record.log", threads=1)
    bc = bc_throughput(args, data, out)
    ckpt = out / "bc_1proc" / "checkpoints" / "last" / "pretrained_model"
    ppo = ppo_throughput(args, ckpt, out)
    write(out, args, bc, ppo)


if __name__ == "__main__":
    main()
