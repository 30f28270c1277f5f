"""Cost of one ``lerobot-train --policy.type=dmpo`` step (update + data loading) per installed stack.

Runs the same training (dataset, batch, steps, seed, one torch thread) with the ``lerobot-train`` of
each given virtual environment, one after the other, and prints the medians of LeRobot's own
``updt_s`` and ``data_s`` log fields (the first logged interval, with warm-up, is dropped)::

    .venv/bin/python examples/benchmarks/bc_step_cost.py --dataset outputs/benchmarks/bc_study/PickCube-v1/data \\
        --venv lerobot-0.6.1=/tmp/venv061 --venv lerobot-0.7.1=.venv

A venv with another LeRobot needs this package installed in it (``pip install -e .`` at a commit
that supports that LeRobot).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
from pathlib import Path

from packaging.version import Version

from lerobot_dmpo import reporting


def measure(venv: Path, dataset: Path, steps: int, batch: int, log_freq: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(venv / "bin" / "lerobot-train"), "--policy.type=dmpo", "--policy.device=cpu",
               "--policy.push_to_hub=false", "--dataset.repo_id=local/cost", f"--dataset.root={dataset}",
               f"--output_dir={Path(tmp) / 'run'}", f"--steps={steps}", f"--batch_size={batch}",
               f"--save_freq={steps}", f"--log_freq={log_freq}", "--num_workers=0", "--seed=0"]
        version = subprocess.run([str(venv / "bin" / "python"), "-c", "import lerobot; print(lerobot.__version__)"],
                                 capture_output=True, text=True, check=True).stdout.strip()
        # the logging switch changed between versions: turn off whichever exists
        cmd.append("--trackio.enable=false" if Version(version) >= Version("0.7") else "--wandb.enable=false")
        proc = subprocess.run(cmd, env=reporting.cli_env(1), capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
        rows = reporting.parse_train_log(proc.stdout + proc.stderr)[1:]
    if not rows:
        raise RuntimeError("no log lines parsed; use more --steps")
    upd = statistics.median(r["updt_s"] for r in rows)
    data = statistics.median(r["data_s"] for r in rows)
    return {"lerobot": version, "updt_s": upd, "data_s": data, "step_s": upd + data, "n_logs": len(rows)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, type=Path)
    p.add_argument("--venv", action="append", required=True, help="NAME=PATH of a virtual environment")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--log-freq", type=int, default=100)
    args = p.parse_args()
    results = {}
    for item in args.venv:
        name, path = item.split("=", 1)
        results[name] = measure(Path(path).resolve(), args.dataset.resolve(), args.steps, args.batch_size,
                                args.log_freq)
        print(f"{name}: {results[name]}", flush=True)
    base = next(iter(results.values()))["step_s"]
    print(f"\n`lerobot-train --policy.type=dmpo`, batch {args.batch_size}, {args.steps} steps, 1 torch thread, "
          f"dataset {args.dataset.name}; medians of LeRobot's per-interval `updt_s` / `data_s`\n")
    print("| stack | lerobot | update s/step | data s/step | total s/step | speed-up vs first row |")
    print("|---|---|---:|---:|---:|---:|")
    for name, r in results.items():
        print(f"| {name} | {r['lerobot']} | {r['updt_s']:.3f} | {r['data_s']:.3f} | {r['step_s']:.3f} | "
              f"{base / r['step_s']:.2f}x |")


if __name__ == "__main__":
    main()
