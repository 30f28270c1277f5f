"""Smoke test of the benchmark script (``make bench``): it runs end to end and prints both tables.

Only the shape of the output is checked: finite positive timings and ratios. No timing asserts
(this machine's cores are shared, latency numbers are noise here).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TEST_ENV

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "benchmarks" / "latency.py"
NUM = r"([0-9]+(?:\.[0-9]+)?)"


def _table_rows(text: str, heading: str) -> list[list[str]]:
    """Cells of the markdown table that follows ``heading`` (header and separator rows dropped)."""
    assert heading in text, f"missing {heading!r} in:\n{text[-3000:]}"
    section = text.split(heading, 1)[1]
    block = []
    for ln in section.splitlines():
        if ln.startswith("|"):
            block.append(ln)
        elif block:
            break
    assert len(block) > 2, f"no table after {heading!r}:\n{section[:2000]}"
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in block[2:]]


def _positive(cell: str) -> float:
    m = re.fullmatch(NUM + r"x?", cell)
    assert m, f"not a number: {cell!r}"
    x = float(m.group(1))
    assert math.isfinite(x) and x > 0, cell
    return x


def test_benchmark_quick_prints_both_tables(tmp_path):
    out = tmp_path / "bench"
    cmd = [sys.executable, str(SCRIPT), "--quick", "--threads", "1", "--repeats", "5", "--train-repeats", "2",
           "--diffusion-down-dims", "16", "32", "--no-progress", "--out", str(out)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    text = proc.stdout
    assert "torch threads 1" in text and "CPU:" in text and "command:" in text

    lat = _table_rows(text, "## (a) Latency per action chunk")
    names = [r[0] for r in lat]
    for expected in ("DMPO one-step", "DMPO 2-step", "DMPO 4-step", "floor: DMPO", "floor: nn.Sequential",
                     "diffusion DDPM-100", "diffusion DDIM-10"):
        assert any(expected in n for n in names), (expected, names)
    for row in lat:
        _, _params, nfe, n, median, p90, r_dmpo, r_floor = row
        assert int(nfe) >= 1 and int(n) >= 1
        for cell in (median, p90, r_dmpo, r_floor):
            _positive(cell)
    dmpo1 = next(r for r in lat if r[0].startswith("DMPO one-step"))
    assert dmpo1[6] == "1.00x"

    train = _table_rows(text, "## (b) BC training step")
    assert len(train) == 6
    methods = {(r[0], r[1]) for r in train}
    for disp in ("off", "infonce_l2"):
        for name in ("MeanFlow, JVP target", "MeanFlow, finite-difference target", "plain flow matching"):
            assert (name, disp) in methods, methods
    for row in train:
        for cell in row[4:]:
            _positive(cell)
        if row[0] == "plain flow matching":
            assert row[-1] == "1.00x"

    # --out: markdown with both tables and JSON with the same rows.
    md = (tmp_path / "bench.md").read_text()
    assert "## (a)" in md and "## (b)" in md
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["meta"]["threads"] == 1
    assert len(data["latency"]["rows"]) == len(lat) and len(data["train"]["rows"]) == 6
    for row in data["latency"]["rows"] + data["train"]["rows"]:
        assert row["median_ms"] > 0 and math.isfinite(row["median_ms"]) and len(row["times_ms"]) == row["n"]


def test_bc_step_cost_quick_prints_every_generator_at_each_batch(tmp_path):
    cmd = [sys.executable, str(SCRIPT.parent / "bc_step_cost.py"), "--quick", "--skip-diffusion", "--batch-sizes", "8",
           "16", "--repeats", "2", "--warmup", "1", "--no-progress", "--out", str(tmp_path / "bc")]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    for b in (8, 16):
        rows = _table_rows(proc.stdout, f"## Batch {b}")
        names = [r[0] for r in rows]
        assert len(rows) == 8 and "flow matching" in names
        assert sum("(before)" in n for n in names) == 2 and any("forward_ad" in n for n in names)
        for row in rows:
            for cell in row[3:-1]:
                _positive(cell)
            assert all(_positive(x) for x in row[-1].split("-"))  # the per-round spread, "lo-hi"
        assert rows[names.index("flow matching")][-2:] == ["1.00x", "1.00x-1.00x"]
    data = json.loads((tmp_path / "bc.json").read_text())
    assert len(data["rows"]) == 16 and all(len(r["times_ms"]) == r["n"] == 2 for r in data["rows"])


def test_one_step_gap_study_runs_and_reports_every_sampler_count(tmp_path):
    script = SCRIPT.parent / "one_step_gap.py"
    cmd = [sys.executable, str(script), "--steps", "5", "--seeds", "1", "--only", "uniform,uniform_interval",
           "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((tmp_path / "results.json").read_text())
    assert [r["variant"] for r in rows] == ["uniform", "uniform_interval"]
    for r in rows:
        assert all(math.isfinite(r[f"err_{k}"]) and r[f"err_{k}"] > 0 for k in (1, 2, 4))


@pytest.mark.slow  # two minutes of CLI start-ups; the demo test runs the same record -> train -> eval chain
def test_bc_study_trains_evaluates_one_and_four_steps_on_held_out_seeds(tmp_path):
    script = SCRIPT.parent / "bc_study.py"
    cmd = [sys.executable, str(script), "--task", "FetchReach-v4", "--demos", "2", "--steps", "4", "--batch-size", "8",
           "--eval-episodes", "2", "--variants", "logit_normal", "--eval-variants", "act2", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    (row,) = json.loads((tmp_path / "FetchReach-v4" / "results.json").read_text())
    for k in (1, 4):
        ev = row[f"{k}-step"]
        assert ev["n_episodes"] == 2 and 0.0 <= ev["success_rate"] <= 1.0
        assert ev["seeds"]["eval_seeds"] == [1_000_000, 1_000_001] and ev["seeds"]["recorded_seeds"] == [0, 1]
    ev = row["eval_variants"]["act2"]  # the same checkpoint re-planning every 2 actions
    assert ev["n_episodes"] == 2 and ev["seeds"]["eval_seeds"] == [1_000_000, 1_000_001]
    log = (tmp_path / "FetchReach-v4" / "logs" / "eval_eval_logit_normal_4_k1_act2.log").read_text()
    assert "--policy.n_action_steps=2" in log and "--policy.num_inference_steps=1" in log
    md = (tmp_path / "FetchReach-v4" / "results.md").read_text()
    assert "Pooled over training seeds" in md and "| logit_normal | 4 | 1 | 2 |" in md
    assert "Inference-time overrides" in md and "| logit_normal | 4 | 1 |" in md.split("Inference-time overrides")[1]
    # a confirmation on other held-out seeds reuses the checkpoint and writes its own table beside the first
    proc = subprocess.run([*cmd, "--eval-seed", "2000000"], env=TEST_ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert "bin/lerobot-train " not in proc.stdout and "bin/lerobot-eval " in proc.stdout  # trained once
    (confirm,) = json.loads((tmp_path / "FetchReach-v4" / "results_evalseed2000000.json").read_text())
    assert confirm["1-step"]["seeds"]["eval_seeds"] == [2_000_000, 2_000_001]
    assert confirm["eval_variants"]["act2"]["seeds"]["eval_seeds"] == [2_000_000, 2_000_001]
    assert json.loads((tmp_path / "FetchReach-v4" / "results.json").read_text())[0]["1-step"]["seeds"] == \
        row["1-step"]["seeds"]  # the default-seed table is left as it was
    assert (tmp_path / "FetchReach-v4" / "one_vs_four_FetchReach-v4.png").is_file()
    assert (tmp_path / "FetchReach-v4" / "inference_FetchReach-v4.png").is_file()


def test_bc_study_refuses_an_unknown_reference_variant(tmp_path):
    cmd = [sys.executable, str(SCRIPT.parent / "bc_study.py"), "--reference", "no_such_variant", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "unknown --reference 'no_such_variant'" in proc.stderr
    assert not any(tmp_path.iterdir())  # refused before recording anything


def test_bc_study_compares_each_variant_with_the_reference_seed_for_seed_and_episode_by_episode():
    """``against_reference`` pairs each run with the reference's run of the same training seed and counts the
    env seeds only one of them solved; checked against a direct count over the committed pixel study, and a
    run whose reference ran on other env seeds is refused, not paired."""
    sys.path.insert(0, str(SCRIPT.parent))
    import bc_study

    rows = json.loads((SCRIPT.parent / "results" / "bc_study_PickCube-v1_pixels64_100demos.json").read_text())
    ref = [r for r in rows if r["variant"] == "strided_no_dispersive"]
    mine = [r for r in rows if r["variant"] == "strided_dispersive"]
    assert len(ref) == len(mine) == 3
    got = bc_study.against_reference(mine, ref, 1)
    only_mine = only_ref = 0
    for r in mine:
        (t,) = [x for x in ref if x["train_seed"] == r["train_seed"]]
        a, b = t["1-step"], r["1-step"]
        assert a["env_seeds"] == b["env_seeds"]
        only_mine += sum(y and not x for x, y in zip(a["episode_successes"], b["episode_successes"], strict=True))
        only_ref += sum(x and not y for x, y in zip(a["episode_successes"], b["episode_successes"], strict=True))
    assert got["paired"][:2] == (only_mine, only_ref) and only_mine + only_ref > 0
    assert got["paired"][2] == pytest.approx(bc_study.reporting.mcnemar_exact(only_mine, only_ref))
    assert got["seeds"] == [0, 1, 2]
    assert got["rate"] == pytest.approx(sum(r["1-step"]["successes"] for r in mine) / 150)
    assert got["ref_rate"] == pytest.approx(sum(r["1-step"]["successes"] for r in ref) / 150)
    assert got["per_seed"] == pytest.approx([100 * (r["1-step"]["success_rate"] - t["1-step"]["success_rate"])
                                             for r, t in zip(mine, ref, strict=True)])
    # a variant run on seeds the reference lacks has nothing to pair with
    assert bc_study.against_reference([{**mine[0], "train_seed": 7}], ref, 1) is None
    shifted = json.loads(json.dumps(mine))
    shifted[0]["1-step"]["env_seeds"] = [s + 1 for s in shifted[0]["1-step"]["env_seeds"]]
    with pytest.raises(ValueError, match="different env seeds"):
        bc_study.against_reference(shifted, ref, 1)


def test_bc_study_refuses_an_unknown_inference_time_override(tmp_path):
    cmd = [sys.executable, str(SCRIPT.parent / "bc_study.py"), "--eval-variants", "act2,act99", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "unknown --eval-variants ['act99']" in proc.stderr
    assert not any(tmp_path.iterdir())  # refused before recording anything


@pytest.mark.slow  # the dispersive study's pixel path: record, train and evaluate from the camera
def test_bc_study_pixels_records_trains_and_evaluates_from_the_camera(tmp_path):
    script = SCRIPT.parent / "bc_study.py"
    cmd = [sys.executable, str(script), "--task", "FetchReach-v4", "--obs-type", "pixels_agent_pos", "--image-size",
           "32", "--demos", "2", "--steps", "2", "--batch-size", "4", "--eval-episodes", "1",
           "--variants", "rec_disp_early", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    study = tmp_path / "FetchReach-v4_pixels32_2demos"
    (row,) = json.loads((study / "results.json").read_text())
    assert "--policy.dispersive_layer=early" in row["overrides"]
    cfg = json.loads((study / "rec_disp_early_2" / "checkpoints" / "last" / "pretrained_model" / "config.json")
                     .read_text())
    assert cfg["input_features"]["observation.images.front"]["shape"] == [3, 32, 32]
    assert cfg["dispersive_layer"] == "early" and cfg["dispersive_variant"] == "infonce_l2"
    for k in (1, 4):
        assert row[f"{k}-step"]["seeds"]["eval_seeds"] == [1_000_000, 1_000_000]  # first and last
    assert "pixels_agent_pos, 32x32 camera" in (study / "results.md").read_text()


def test_bc_study_variant_names_pin_the_dispersive_term_and_the_recipe_off_is_the_default():
    """A study variant names one training whatever the package defaults are: every variant but
    ``default`` spells out the dispersive term (on until the study measured it), and the recipe with the
    term off (``rec_no_dispersive``) sets every field it names to the package default."""
    sys.path.insert(0, str(SCRIPT.parent))
    import bc_study

    from lerobot_dmpo.configuration_dmpo import DMPOConfig

    for name, flags in bc_study.VARIANTS.items():
        named = [f for f in flags if f.startswith("--policy.dispersive_variant=")]
        assert len(named) == (0 if name == "default" else 1), (name, flags)
    assert "--policy.dispersive_variant=infonce_l2" in bc_study.VARIANTS["obs2_mix_0.25"]
    fields = DMPOConfig.__dataclass_fields__
    off = dict(f.removeprefix("--policy.").split("=", 1) for f in bc_study.VARIANTS["rec_no_dispersive"])
    assert off.keys() == {"dispersive_variant", "n_obs_steps", "horizon", "uniform_time_fraction"}
    for key, value in off.items():
        assert str(fields[key].default) == value, (key, fields[key].default, value)
    assert bc_study._set(["--a=1", "--b=2"], "--a=3", "--c=4") == ["--b=2", "--a=3", "--c=4"]
    # the pixel study's variants are their state-study twins with the strided ViT stem, and `make
    # bench-dispersive` runs every one of them against the defaults
    twins = {"strided_no_dispersive": "rec_no_dispersive", "strided_dispersive": "obs2_mix_0.25"}
    strided = [n for n in bc_study.VARIANTS if n.startswith("strided_")]
    assert len(strided) == 8
    for name in strided:
        twin = twins.get(name, name.replace("strided_", "rec_"))
        assert bc_study.VARIANTS[name] == [*bc_study.VARIANTS[twin], "--policy.vit_stem=strided"], name
    make = (SCRIPT.parents[2] / "Makefile").read_text()
    listed = re.search(r"^DISPERSIVE_VARIANTS \?= (\S+)$", make, re.M).group(1).split(",")
    assert sorted(listed) == sorted(strided), listed
    args = re.search(r"^DISPERSIVE_ARGS \?= (.+)$", make, re.M).group(1).split()
    assert args[args.index("--reference") + 1] == "strided_no_dispersive", args


def _bc_study_args(stem: str):
    """The ``bc_study.py`` flags a committed ``results/<stem>.json`` was run with, read from its name:
    ``bc_study_<task>[_pixels<size>_<n>demos | _<n>demos | _<label>][_evalseed<seed>]``."""
    import argparse

    import bc_study

    task, rest = re.fullmatch(r"bc_study_(PickCube-v1|FetchPickAndPlace-v4)(.*)", stem).groups()
    args = argparse.Namespace(task=task, obs_type="state", image_size=64, demos=100, seed=0, batch_size=64,
                              eval_episodes=100, eval_seed=None)
    if m := re.search(r"_pixels(\d+)_(\d+)demos", rest):
        args.obs_type, args.image_size, args.demos = "pixels_agent_pos", int(m[1]), int(m[2])
    elif m := re.search(r"_(\d+)demos", rest):
        args.demos = int(m[1])
    if m := re.search(r"_evalseed(\d+)", rest):
        args.eval_seed = int(m[1])
    args.eval_seed = bc_study._eval_seed(args)
    md = (SCRIPT.parent / "results" / f"{stem}.md").read_text()  # a table against a reference variant names it
    args.reference = m[1] if (m := re.search(r"^Against `([\w.-]+)`", md, re.M)) else None
    return args


def test_every_committed_bc_study_table_regenerates_from_its_json(tmp_path, monkeypatch):
    """Each ``results/bc_study_*.md`` is what ``bc_study.write`` makes of the JSON beside it, byte for byte:
    no table row without its per-run result, and the header's episode count and env seeds are those the
    rows were evaluated on, not the defaults of the command that rewrote it (the pixel study ran 50
    episodes per cell, the state studies 100)."""
    sys.path.insert(0, str(SCRIPT.parent))
    import bc_study

    for plot in ("plot_pooled", "plot_learning_curves", "plot_eval_variants"):  # the tables are under test
        monkeypatch.setattr(bc_study, plot, lambda *a, **k: None)
    committed = sorted((SCRIPT.parent / "results").glob("bc_study_*.json"))
    assert len(committed) >= 7
    for path in committed:
        args = _bc_study_args(path.stem)
        out = tmp_path / path.stem
        out.mkdir()
        rows = json.loads(path.read_text())
        bc_study.write(out, args, rows)
        (md,) = out.glob("results*.md")
        assert md.read_text() == path.with_suffix(".md").read_text(), path.name
        header = md.read_text().splitlines()[0]
        first = min(r["1-step"]["seeds"]["eval_seeds"][0] for r in rows)
        n = {r[f"{k}-step"]["n_episodes"] for r in rows for k in (1, 4)}
        sizes = str(min(n)) if len(n) == 1 else f"{min(n)}-{max(n)}"
        assert f"over {sizes} held-out episodes" in header and f"env seeds {first}-" in header, (path.name, header)
    pixels = json.loads((SCRIPT.parent / "results" / "bc_study_PickCube-v1_pixels64_100demos.json").read_text())
    assert {r["1-step"]["n_episodes"] for r in pixels} == {50}  # so the header check above is not vacuous


def test_diffusion_baseline_report_regenerates_the_committed_table_and_refuses_an_unknown_variant(tmp_path):
    """``diffusion_baseline.py --report-only`` rebuilds results.md from results.json alone (with the sizes of
    the run, whatever this command's flags): the committed PickCube table comes back byte for byte; asking
    for the DMPO rows of a variant the BC study does not have stops with the variants it has."""
    results = SCRIPT.parent / "results"
    script = SCRIPT.parent / "diffusion_baseline.py"
    (tmp_path / "PickCube-v1").mkdir()
    (tmp_path / "PickCube-v1" / "results.json").write_bytes(
        (results / "diffusion_baseline_PickCube-v1.json").read_bytes())
    cmd = [sys.executable, str(script), "--task", "PickCube-v1", "--report-only", "--out", str(tmp_path),
           "--steps", "600", "--save-every", "600"]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = (tmp_path / "PickCube-v1" / "results.md").read_text()
    assert table == (results / "diffusion_baseline_PickCube-v1.md").read_text()
    assert "| DMPO 1 step (rec_no_dispersive, seed 2) |" in table and "| diffusion DDPM-100 |" in table

    study = tmp_path / "study" / "PickCube-v1"
    study.mkdir(parents=True)
    (study / "results.json").write_text(json.dumps([{"variant": "obs2_mix_0.25"}]))
    proc = subprocess.run([*cmd, "--bc-study", str(tmp_path / "study"), "--dmpo-variant", "nope"],
                          env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "'nope' is not in" in proc.stderr and "['obs2_mix_0.25']" in proc.stderr


def test_every_committed_diffusion_report_regenerates_from_its_json(tmp_path, monkeypatch):
    """Each committed ``diffusion_baseline_*`` / ``diffusion_same_budget_*`` report is what
    ``write_report`` makes of its JSON with the run's own arguments (stored in it), byte for byte."""
    import argparse

    sys.path.insert(0, str(SCRIPT.parent))
    import diffusion_baseline

    from lerobot_dmpo import reporting

    monkeypatch.setattr(reporting, "plot_curves", lambda *a, **k: None)  # the tables are under test
    results = SCRIPT.parent / "results"
    committed = sorted([*results.glob("diffusion_baseline_*.json"), *results.glob("diffusion_same_budget_*.json")])
    assert len(committed) >= 6
    for path in committed:
        res = json.loads(path.read_text())
        out = tmp_path / path.stem
        out.mkdir()
        diffusion_baseline.write_report(out, argparse.Namespace(**res["args"]), res)
        assert (out / "results.md").read_text() == path.with_suffix(".md").read_text(), path.name


def test_diffusion_lr_sweep_compares_runs_that_differ_in_lr_only_and_its_committed_report_regenerates(tmp_path):
    """``--lr-sweep`` gathers finished runs (one ``--out`` each) into one table: the committed Fetch sweep's
    report comes back byte for byte from its JSON; the best final DDIM-10 rows (ties too) are in bold; runs that
    differ in anything but the lr (here the step count) or share an lr are refused with the field named."""
    results = SCRIPT.parent / "results"
    script = SCRIPT.parent / "diffusion_baseline.py"
    task = "FetchPickAndPlace-v4"
    sweep = json.loads((results / f"diffusion_lr_sweep_{task}.json").read_text())
    (tmp_path / "sweep" / task).mkdir(parents=True)
    (tmp_path / "sweep" / task / "lr_sweep.json").write_text(json.dumps(sweep))
    base = [sys.executable, str(script), "--task", task]
    proc = subprocess.run([*base, "--lr-sweep", "--report-only", "--out", str(tmp_path / "sweep")], env=TEST_ENV,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = (tmp_path / "sweep" / task / "lr_sweep.md").read_text()
    assert table == (results / f"diffusion_lr_sweep_{task}.md").read_text()
    assert (tmp_path / "sweep" / task / f"diffusion_lr_sweep_{task}.png").stat().st_size > 0
    lrs = [r["lr"] for r in sweep["runs"]]
    assert len(lrs) >= 3 and lrs == sorted(lrs) and 1e-4 in lrs
    top = max(r["curve"][-1]["ddim10"]["success_rate"] for r in sweep["runs"])
    best = [f"| {r['lr']:g} | {sweep['args']['steps']} |" for r in sweep["runs"]
            if r["curve"][-1]["ddim10"]["success_rate"] == top]
    bold = [line for line in table.splitlines() if "**" in line]
    assert len(bold) == len(best) >= 1
    assert [line[:len(b)] for line, b in zip(bold, best, strict=True)] == best

    # two runs of the sweep written back as results.json files, one with another step count
    sys.path.insert(0, str(SCRIPT.parent))
    import diffusion_baseline

    outs = []
    for i, r in enumerate(sweep["runs"][:2]):
        res = {**r, "args": {**sweep["args"], "lr": r["lr"]}, "train_flags": sweep["train_flags"]}
        if i:
            res["args"]["steps"] = 600
        (tmp_path / f"run{i}" / task).mkdir(parents=True)
        (tmp_path / f"run{i}" / task / "results.json").write_text(json.dumps(res))
        outs.append(tmp_path / f"run{i}")
    with pytest.raises(SystemExit, match=r"the runs differ in steps \(\[600, 9000\]\)"):
        diffusion_baseline.collect_lr_sweep(task, outs)
    with pytest.raises(SystemExit, match="two runs have the same lr"):
        diffusion_baseline.collect_lr_sweep(task, [outs[0], outs[0]])
    with pytest.raises(SystemExit, match="at least two runs"):
        diffusion_baseline.collect_lr_sweep(task, outs[:1])
    (tmp_path / "run1" / task / "results.json").unlink()
    with pytest.raises(SystemExit, match=f"run1/{task}/results.json does not exist"):
        diffusion_baseline.collect_lr_sweep(task, outs)


def test_vit_stem_cost_times_every_stem_side_by_side(tmp_path):
    out = tmp_path / "vit_stem_cost"
    cmd = [sys.executable, str(SCRIPT.parent / "vit_stem_cost.py"), "--quick", "--out", str(out)]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    rows = {r["stem"]: r for r in json.loads(out.with_name("vit_stem_cost.json").read_text())["rows"]}
    assert list(rows) == ["conv", "strided", "patchify"]
    for r in rows.values():
        assert r["train"]["n"] == 2 and r["chunk"]["n"] == 4
        assert all(math.isfinite(x) and x > 0 for x in (r["train"]["median_ms"], r["chunk"]["median_ms"],
                                                          r["train_speedup_vs_conv"], r["chunk_speedup_vs_conv"]))
    assert rows["conv"]["train_speedup_vs_conv"] == 1.0
    # the cheaper stems are smaller: the conv stem's patch convolution has width/2 input channels
    assert rows["conv"]["params"]["stem"] > rows["strided"]["params"]["stem"] > rows["patchify"]["params"]["stem"]
    assert "| `patchify` |" in out.with_name("vit_stem_cost.md").read_text()
