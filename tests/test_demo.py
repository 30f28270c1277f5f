"""The main job (``make demo``) at a tiny size: it runs end to end and evaluates on held-out seeds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TEST_ENV

DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo.py"


@pytest.mark.integration
def test_demo_runs_and_its_evaluation_seeds_are_disjoint_from_the_recording(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, str(DEMO), "--episodes", "3", "--bc-steps", "10", "--batch-size", "16",
           "--eval-episodes", "3", "--ppo-frames", "256",
           "--ppo-args=--env_steps_per_batch=128 --num_envs=2 --eval_every=0 --critic_warmup_iters=0",
           "--out", str(out)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
    assert (out / "report.md").is_file()
    summary = json.loads((out / "summary.json").read_text())
    recorded = {e["env_seed"] for e in json.loads((out / "data" / "meta" / "dmpo_record.json").read_text())["episodes"]}
    assert len(recorded) == 3
    for name, sub in (("BC (one-step)", "eval_bc"), ("BC + PPO", "eval_ppo")):
        info = json.loads((out / sub / "eval_info.json").read_text())
        evaluated = {e["seed"] for task in info["per_task"] for e in task["metrics"]["per_episode"]}
        assert len(evaluated) == 3 and not evaluated & recorded, (evaluated, recorded)
        assert summary["evals"][name]["seeds"]["eval_seeds"] == [min(evaluated), max(evaluated)]
    # dmpo-finetune's own evaluation is held out too, and logs both scores
    rows = [json.loads(line) for line in (out / "ppo" / "metrics.jsonl").read_text().splitlines()]
    assert {"eval_success", "eval_sampled_success"} <= set(rows[0])
    report = (out / "report.md").read_text()
    assert "held out" in report
