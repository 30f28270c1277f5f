"""``make gpu-check`` (scripts/gpu_check.py) cannot rot: its ``--dry-run`` runs every stage on the CPU at
tiny sizes, and the report's JSON must show each stage ran and gave positive, finite numbers.

No timing is asserted (the dry run's "GPU" column runs on the CPU, and this machine's cores are shared);
the goals are computed but not judged. Without CUDA the real run says so in one line and exits 0.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TEST_ENV

pytestmark = pytest.mark.integration

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gpu_check.py"
STAGES = ["env", "gpu_tests", "latency", "bc_step", "record", "train", "eval", "ppo_cpu", "ppo_gpu_256",
          "ppo_gpu_1024"]


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_dry_run_exercises_every_stage_and_writes_the_report(tmp_path):
    out = tmp_path / "gpu_check"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--out", str(out)], env=TEST_ENV,
                          capture_output=True, text=True, timeout=600)
    report_file = out / "gpu_check.json"
    assert report_file.is_file(), f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    report = json.loads(report_file.read_text())
    stages = report["stages"]
    bad = {n: (s["status"], s.get("error"), "\n".join(s.get("log_tail", [])[-15:]))
           for n, s in stages.items() if s["status"] != "ok"}
    assert not bad, bad
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert report["dry_run"] is True and report["stage_order"] == STAGES
    for name in STAGES:
        assert _positive(stages[name]["seconds"]) and stages[name]["seconds"] <= stages[name]["timeout_s"]
        assert (out / stages[name]["log"]).is_file()

    env = stages["env"]["result"]
    assert env["mismatched"] == [] and env["torch_cuda_build"]  # the pinned torch is a CUDA build

    tests = stages["gpu_tests"]["result"]
    assert tests["counts"]["failed"] == tests["counts"]["error"] == 0
    assert len(tests["tests"]) >= 5 and {t["outcome"] for t in tests["tests"]} <= {"passed", "skipped"}

    lat = stages["latency"]["result"]["rows"]
    assert {(r["role"], r["nfe"], r["batch"]) for r in lat} == {
        (role, nfe, b) for role in ("gpu", "cpu") for nfe in (1, 10, 100) for b in (1, 4)}
    assert len(stages["latency"]["result"]["same_network_params"]) == 1  # one network for the three samplers
    for r in lat:
        assert _positive(r["median_ms"]) and _positive(r["p90_ms"]) and _positive(r["ratio_vs_one_step"]), r
        assert r["role"] == "cpu" or _positive(r["gpu_speedup"]), r
    bc = stages["bc_step"]["result"]["rows"]
    assert len(bc) == 12 and {r["method"] for r in bc} == {
        "MeanFlow, JVP target", "MeanFlow, finite-difference target", "plain flow matching"}
    for r in bc:
        assert _positive(r["median_ms"]) and _positive(r["samples_per_s"]) and _positive(r["ratio_vs_flow_matching"])

    rec, train, ev = (stages[n]["result"] for n in ("record", "train", "eval"))
    assert rec["episodes"] == 1 and rec["frames"] > 0
    assert train["last_step"] == train["steps"] == 4 and math.isfinite(train["last_loss"])
    assert train["device"] == "cpu" and _positive(train["seconds_cli"])
    assert ev["n_episodes"] == 1 and 0.0 <= ev["success_rate"] <= 1.0
    for name in ("ppo_cpu", "ppo_gpu_256", "ppo_gpu_1024"):
        r = stages[name]["result"]
        assert r["checkpoint_source"] == "the train stage's checkpoint", r
        assert r["iterations"] == 2 and r["env_steps"] > 0
        assert _positive(r["ppo_env_steps_per_s"]) and _positive(r["collector_env_steps_per_s"]), r
        assert r["sim_backend"] == "cpu" and r["dry_run_substitute"] is (name != "ppo_cpu")

    goals = report["goals"]
    assert len(goals) == 3
    for g in goals:
        assert _positive(g["value"]) and g["judged"] is False and g["passed"] is None, g

    lines = proc.stdout.strip().splitlines()
    assert lines[-1] == report["summary"] and lines[-1].startswith("gpu-check [dry run, CPU only]: 10/10 stages ok")
    md = (out / "gpu_check.md").read_text()
    for heading in ("## Goals", "## Stages", "## Latency per action chunk", "## BC training step",
                    "## PPO env steps per second", "## lerobot-train and lerobot-eval"):
        assert heading in md, heading


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the real check would run")
def test_without_cuda_the_real_run_says_so_in_one_line_and_exits_0(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path / "out")], env=TEST_ENV,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpu-check: no CUDA device"), proc.stdout
    assert not (tmp_path / "out").exists()
