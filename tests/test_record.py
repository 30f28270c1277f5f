"""``dmpo-record``: expert demonstrations into a LeRobotDataset v3 (layout, stats, determinism, bad input)."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import TEST_ENV, VENV_BIN, run_cli

from lerobot_dmpo.envs import record as record_mod
from lerobot_dmpo.envs.record import SIDECAR_NAME, main, record_dataset
from lerobot_dmpo.envs.tasks import get_task

TASK = "FetchPickAndPlace-v4"  # fastest simulator (~800 steps/s); PickCube is covered by test_lerobot_eval
N_EPISODES = 4
SEED = 3


def _load(root: Path, repo_id: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def _data_frame(root: Path) -> pd.DataFrame:
    files = sorted((root / "data").rglob("*.parquet"))
    assert files, f"no parquet data under {root}"
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def _leftovers(root: Path) -> list[Path]:
    return sorted(root.parent.glob(f".{root.name}.recording-*"))


def _recording_has_data(root: Path) -> bool:
    """A recording of ``root`` is under way and has saved an episode (a parquet file)."""
    return any(next(tmp.rglob("*.parquet"), None) for tmp in _leftovers(root))


def _start_recording(root: Path) -> subprocess.Popen:
    cmd = [str(VENV_BIN / "dmpo-record"), f"--task={TASK}", f"--root={root}", "--n_episodes=100000",
           "--progress=false"]
    return subprocess.Popen(cmd, env=TEST_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_data(procs: dict[Path, subprocess.Popen], timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not all(_recording_has_data(root) for root in procs):
        for proc in procs.values():
            assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "recording never started"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def cli_dataset(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """The CLI, as a user runs it."""
    root = tmp_path_factory.mktemp("rec") / "fetch"
    proc = run_cli(["dmpo-record", f"--task={TASK}", f"--root={root}", f"--n_episodes={N_EPISODES}",
                    f"--seed={SEED}"], timeout=300)
    return root, proc


def test_cli_writes_a_loadable_dataset(cli_dataset):
    root, proc = cli_dataset
    out = proc.stdout + proc.stderr
    assert "expert success" in out and f"over {N_EPISODES} episodes" in out, out[-2000:]
    assert "dmpo-record " + TASK in out  # the tqdm bar
    spec = get_task(TASK)
    side = json.loads((root / "meta" / SIDECAR_NAME).read_text())
    assert side["task"] == TASK and side["seed"] == SEED and side["n_episodes_attempted"] == N_EPISODES
    assert [e["env_seed"] for e in side["episodes"]] == [SEED + i for i in range(N_EPISODES)]
    assert 0.0 <= side["expert_success_rate"] <= 1.0 and set(side["strategies"]) == set(spec.make_expert().strategies)

    ds = _load(root, "local/fetch")  # default repo_id: local/<root name>
    assert ds.num_episodes == N_EPISODES
    lengths = [e["length"] for e in side["episodes"]]
    assert ds.num_frames == sum(lengths) == side["n_frames"]
    assert ds.fps == spec.fps
    feats = ds.features
    assert feats["observation.state"]["dtype"] == "float32" and tuple(feats["observation.state"]["shape"]) == (spec.state_dim,)
    assert feats["action"]["dtype"] == "float32" and tuple(feats["action"]["shape"]) == (spec.action_dim,)
    for key, dtype in (("next.reward", "float32"), ("next.done", "bool"), ("next.success", "bool"),
                       ("episode_strategy", "int64")):
        assert feats[key]["dtype"] == dtype and tuple(feats[key]["shape"]) == (1,), key
    assert not any(k.startswith("observation.images") for k in feats)

    item = ds[0]
    assert item["task"] == spec.description
    assert tuple(item["observation.state"].shape) == (spec.state_dim,)

    # stats: present for every feature the policy normalises, and equal to the data's
    df = _data_frame(root)
    state = np.stack(df["observation.state"].to_numpy())
    action = np.stack(df["action"].to_numpy())
    st = ds.meta.stats
    np.testing.assert_allclose(np.asarray(st["observation.state"]["mean"]), state.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(st["observation.state"]["min"]), state.min(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(st["action"]["max"]), action.max(0), rtol=1e-6)
    assert np.all(np.abs(action) <= 1.0)

    # per-episode flags: done only on the last frame, success there iff the expert succeeded,
    # one strategy per episode matching the sidecar
    for ep, info in enumerate(side["episodes"]):
        rows = df[df["episode_index"] == ep]
        assert len(rows) == info["length"]
        done = rows["next.done"].to_numpy().astype(bool)
        assert done[-1] and not done[:-1].any()
        assert bool(rows["next.success"].to_numpy()[-1]) == info["success"]
        assert rows["next.success"].to_numpy()[:-1].sum() == 0  # episodes terminate on success
        strategies = set(rows["episode_strategy"].to_numpy().tolist())
        assert strategies == {side["strategies"].index(info["strategy"])}
        assert rows["frame_index"].tolist() == list(range(info["length"]))


def test_same_seed_gives_identical_data(cli_dataset, tmp_path):
    root_a, _ = cli_dataset
    report = record_dataset(TASK, tmp_path / "again", N_EPISODES, seed=SEED, progress=False)
    a, b = _data_frame(root_a), _data_frame(tmp_path / "again")
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    side_a = json.loads((root_a / "meta" / SIDECAR_NAME).read_text())
    side_b = json.loads((tmp_path / "again" / "meta" / SIDECAR_NAME).read_text())
    assert {k: v for k, v in side_a.items() if k != "repo_id"} == {k: v for k, v in side_b.items() if k != "repo_id"}
    # (LeRobot writes stats keys in set order, which varies between processes: compare parsed)
    assert json.loads((root_a / "meta" / "stats.json").read_text()) == json.loads(
        (tmp_path / "again" / "meta" / "stats.json").read_text())
    assert report.n_frames == len(a)

    other = record_dataset(TASK, tmp_path / "other", 2, seed=SEED + 100, progress=False)
    c = _data_frame(tmp_path / "other")
    assert other.n_episodes == 2
    assert not np.allclose(np.stack(a["observation.state"].to_numpy())[0], np.stack(c["observation.state"].to_numpy())[0])


def test_only_success_keeps_successful_episodes(tmp_path):
    # A 20-step limit makes the expert fail on some seeds (it needs 13-28 steps).
    report = record_dataset(TASK, tmp_path / "ok", 10, seed=0, max_episode_steps=20, only_success=True,
                            progress=False)
    assert 0 < report.n_kept < report.n_episodes == 10
    assert report.success_rate == pytest.approx(report.n_kept / 10)
    assert all(e.kept == e.success for e in report.episodes)
    kept = [e for e in report.episodes if e.kept]
    assert [e.episode_index for e in kept] == list(range(len(kept)))
    ds = _load(tmp_path / "ok", "local/ok")
    assert ds.num_episodes == report.n_kept and ds.num_frames == sum(e.length for e in kept)
    df = _data_frame(tmp_path / "ok")
    assert df.groupby("episode_index")["next.success"].last().all()
    assert set(report.success_rate_per_strategy) <= set(get_task(TASK).make_expert().strategies)

    with pytest.raises(ValueError, match="kept nothing"):
        record_dataset(TASK, tmp_path / "none", 2, max_episode_steps=3, only_success=True, progress=False)
    assert not (tmp_path / "none").exists() and not _leftovers(tmp_path / "none")


def test_forced_strategy_and_pixels(tmp_path):
    report = record_dataset(TASK, tmp_path / "px", 2, seed=1, obs_type="pixels_agent_pos", image_size=32,
                            strategy="top_lift", repo_id="me/px", progress=False)
    assert {e.strategy for e in report.episodes} == {"top_lift"}
    assert report.episodes_per_strategy == {"top_lift": 2}
    ds = _load(tmp_path / "px", "me/px")
    ft = ds.features["observation.images.front"]
    assert ft["dtype"] == "image" and tuple(ft["shape"]) == (32, 32, 3)
    img = ds[0]["observation.images.front"]
    assert tuple(img.shape) == (3, 32, 32) and 0.0 <= float(img.min()) and float(img.max()) <= 1.0
    assert float(img.std()) > 0.01  # a real rendering, not a blank frame
    assert tuple(np.asarray(ds.meta.stats["observation.images.front"]["mean"]).shape) == (3, 1, 1)

    with pytest.raises(ValueError, match="strategy 'sideways' is unknown"):
        record_dataset(TASK, tmp_path / "bad", 1, strategy="sideways", progress=False)
    assert not (tmp_path / "bad").exists()


def test_existing_root_is_never_overwritten(tmp_path, capsys):
    root = tmp_path / "exists"
    root.mkdir()
    (root / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="pick a new --root or delete"):
        record_dataset(TASK, root, 1, progress=False)
    assert (root / "keep.txt").read_text() == "mine" and sorted(p.name for p in root.iterdir()) == ["keep.txt"]
    assert main([f"--task={TASK}", f"--root={root}", "--n_episodes=1"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_unknown_task_lists_the_known_ones(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown task 'PickCub-v1'; known tasks: ") as exc:
        record_dataset("PickCub-v1", tmp_path / "x", 1, progress=False)
    assert "PickCube-v1" in str(exc.value) and TASK in str(exc.value)
    assert main(["--task=PickCub-v1", f"--root={tmp_path / 'x'}"]) == 2
    assert "known tasks" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["--list_tasks=true"]) == 0 and "PickCube-v1" in capsys.readouterr().out
    assert main(["--list-tasks"]) == 0 and "PickCube-v1" in capsys.readouterr().out  # the earlier spelling
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0 and "--only_success bool" in capsys.readouterr().out
    assert main(["--obs_type=rgb"]) == 2 and "--obs_type='rgb' is unknown" in capsys.readouterr().err
    assert main(["--n_episodes=many"]) == 2 and "many" in capsys.readouterr().err


def test_interrupted_recording_leaves_no_dataset(tmp_path, monkeypatch):
    """KeyboardInterrupt in the middle of episode 2: nothing at root, no temp dir, nothing loads."""
    spec = get_task(TASK)
    base = type(spec.make_expert())

    class InterruptedExpert(base):
        calls = 0

        def act(self, env, obs):
            InterruptedExpert.calls += 1
            if InterruptedExpert.calls == 35:
                raise KeyboardInterrupt
            return super().act(env, obs)

    monkeypatch.setattr(record_mod, "get_task", lambda name: dataclasses.replace(spec, make_expert=InterruptedExpert))
    root = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        record_dataset(TASK, root, 5, progress=False)
    assert InterruptedExpert.calls == 35
    assert not root.exists() and not _leftovers(root)
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # fail fast instead of the Hub
    with pytest.raises(OSError):  # nothing on disk: LeRobot falls back to the (offline) Hub and fails
        _load(root, "local/interrupted")


def test_ctrl_c_of_the_cli_leaves_no_dataset(tmp_path):
    root = tmp_path / "sigint"
    cmd = [str(VENV_BIN / "dmpo-record"), f"--task={TASK}", f"--root={root}", "--n_episodes=100000",
           "--progress=false"]
    # A runner started in the background (CI, nohup) ignores SIGINT and its children inherit that;
    # give the recorder the default disposition so Python turns SIGINT into KeyboardInterrupt.
    proc = subprocess.Popen(cmd, env=TEST_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not _recording_has_data(root):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "recording never started"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert "no dataset was written" in err
    assert not root.exists() and not _leftovers(root)


def test_mixed_quality_dataset_has_the_stated_fractions(tmp_path):
    """Offline-RL data: exact counts per kind, the sparse reward, the kind stored per frame."""
    root = tmp_path / "mixed"
    rc = main([f"--task={TASK}", f"--root={root}", "--n_episodes=10", f"--seed={SEED}", "--progress=false",
               "--quality_mix=expert=0.5,noisy=0.3,random=0.2", "--noise_std=0.5", "--reward=sparse"])
    assert rc == 0
    side = json.loads((root / "meta" / SIDECAR_NAME).read_text())
    kinds = [e["quality"] for e in side["episodes"]]
    assert {k: kinds.count(k) for k in record_mod.QUALITIES} == {"expert": 5, "noisy": 3, "random": 2}
    assert kinds != sorted(kinds, key=record_mod.QUALITIES.index)  # shuffled, not in blocks
    df = _data_frame(root)
    for ep in side["episodes"]:
        rows = df[df["episode_index"] == ep["episode_index"]]
        assert len(rows) == ep["length"]
        assert set(np.stack(rows["episode_quality"]).ravel()) == {record_mod.QUALITIES.index(ep["quality"])}
    reward = np.stack(df["next.reward"]).ravel()
    success = np.stack(df["next.success"]).ravel()
    np.testing.assert_array_equal(reward, success.astype(np.float32))  # sparse: 1 exactly on success
    rates = side["success_rate_per_quality"]
    assert rates["expert"] == 1.0 and rates["random"] == 0.0  # the scripted expert never fails here
    assert _load(root, "local/mixed").num_episodes == 10


def test_mixed_quality_bad_input_names_the_field(tmp_path, capsys):
    for mix, msg in (("expert=0.5,noisy=0.2", "sum to 1"), ("expert=0.5,great=0.5", "great"),
                     ("expert=half,noisy=0.5", "half")):
        assert main([f"--task={TASK}", f"--root={tmp_path / 'x'}", f"--quality_mix={mix}"]) == 2
        err = capsys.readouterr().err
        assert "quality_mix" in err and msg in err
    with pytest.raises(ValueError, match="only_success"):
        record_dataset(TASK, tmp_path / "y", 4, quality_mix="expert=0.5,random=0.5", only_success=True)
    assert main([f"--task={TASK}", f"--root={tmp_path / 'z'}", "--reward=dense"]) == 2
    assert "--reward" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


# A recording process at the point where kill -9 leaves the most behind: it has claimed its work folder (the
# owner file dmpo-record writes first) and written data. It runs the module's own code without the simulator,
# so it starts in about a second instead of the tens of seconds of the console script's imports.
_CLAIM_AND_WAIT = """
import sys, time
from pathlib import Path
from lerobot_dmpo.envs.record import _claim_work_dir
work = _claim_work_dir(Path(sys.argv[1]))
(work / "dataset" / "data").mkdir(parents=True)
(work / "dataset" / "data" / "file-000.parquet").write_bytes(bytes(200_000))
time.sleep(600)
"""


def test_sigterm_cleans_up_and_a_run_after_kill_9_removes_only_the_dead_recording(tmp_path, capsys):
    """Two recordings in one folder: ``kill -9`` of one leaves its hidden folder; the next run there removes
    it (its process is gone) and keeps the other's (a real ``dmpo-record``, alive, still recording) and a
    folder whose owner it cannot know (written by an earlier version); SIGTERM of the live one then ends it
    like Ctrl-C: one line, rc 143, nothing left."""
    parent = tmp_path / "data"
    parent.mkdir()
    unknown = parent / ".old.recording-0123abcd"  # an earlier version's folder: no owner recorded
    (unknown / "meta").mkdir(parents=True)
    (unknown / "meta" / "info.json").write_text("{}" + " " * 2046)
    killed_root, live_root = parent / "killed", parent / "live"
    procs = {live_root: _start_recording(live_root),
             killed_root: subprocess.Popen([sys.executable, "-c", _CLAIM_AND_WAIT, str(killed_root)], env=TEST_ENV,
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)}
    try:
        _wait_for_data(procs)
        procs[killed_root].kill()
        assert procs[killed_root].wait(timeout=30) == -signal.SIGKILL
        (stale,) = _leftovers(killed_root)
        (live,) = _leftovers(live_root)
        owner = json.loads((live / record_mod.OWNER_NAME).read_text())  # what the real recorder wrote first
        assert owner["pid"] == procs[live_root].pid and owner["root"] == str(live_root)
        stale_kb = sum(f.stat().st_size for f in stale.rglob("*") if f.is_file()) / 1024
        assert stale_kb > 195

        assert main([f"--task={TASK}", f"--root={parent / 'next'}", "--n_episodes=1", "--progress=false"]) == 0
        err = capsys.readouterr().err
        removed = [line for line in err.splitlines() if "removed" in line]
        assert removed == [f"dmpo-record: removed {stale} ({stale_kb:.0f} KB), left by a killed recording "
                           f"(process {procs[killed_root].pid} is gone)"], err
        assert not stale.exists()
        kept = [line for line in err.splitlines() if "owner is unknown" in line]
        assert len(kept) == 1 and str(unknown) in kept[0] and "delete" in kept[0], err
        assert unknown.is_dir() and live.is_dir() and str(live) not in err  # the live recording is untouched
        assert procs[live_root].poll() is None and _recording_has_data(live_root)
        assert (parent / "next" / "meta" / SIDECAR_NAME).is_file() and not _leftovers(parent / "next")

        procs[live_root].send_signal(signal.SIGTERM)
        _, live_err = procs[live_root].communicate(timeout=60)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    assert procs[live_root].returncode == 143, live_err[-3000:]
    assert live_err.strip().splitlines()[-1] == "dmpo-record: terminated (SIGTERM); no dataset was written"
    assert "Traceback" not in live_err
    assert not live_root.exists() and not _leftovers(live_root) and not live.exists()


def test_stale_work_folders_are_removed_only_when_their_owner_is_provably_gone(tmp_path, capsys):
    """The owner checks one by one (in-process, no simulator): only a folder whose process is checkably
    gone is removed; a live owner's, another machine's or container's, or an unreadable one's are kept."""
    import socket

    here = json.loads((record_mod._claim_work_dir(tmp_path / "probe") / record_mod.OWNER_NAME).read_text())
    gone = subprocess.Popen(["true"])
    gone.wait()  # a real pid whose process has exited (and been reaped)
    cases = {
        "live": {**here},  # this test process
        "gone": {**here, "pid": gone.pid, "start": None},
        "reused": {**here, "start": str(int(here["start"]) + 1)},  # this pid, but a process started at another time
        "other_host": {**here, "pid": gone.pid, "host": socket.gethostname() + "-other"},
        "other_boot": {**here, "pid": gone.pid, "boot_id": "0" * 32},
        "other_container": {**here, "pid": gone.pid, "pid_ns": "pid:[1]"},
        "damaged": None,
    }
    for name, owner in cases.items():
        work = tmp_path / f".{name}.recording-00000000"
        (work / "dataset").mkdir(parents=True)
        (work / "dataset" / "blob").write_bytes(bytes(10_240))
        (work / record_mod.OWNER_NAME).write_text(json.dumps(owner) if owner else "{not json")
    record_mod._clean_stale_recordings(tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    left = sorted(p.name.split(".")[1] for p in tmp_path.glob(".*.recording-*"))
    assert left == ["damaged", "live", "other_boot", "other_container", "other_host", "probe"]
    assert [line for line in err if "removed" in line] == [
        f"dmpo-record: removed {tmp_path}/.gone.recording-00000000 (10 KB), left by a killed recording "
        f"(process {gone.pid} is gone)",
        f"dmpo-record: removed {tmp_path}/.reused.recording-00000000 (10 KB), left by a killed recording "
        f"(process {here['pid']} is gone (its id now belongs to another process))"]
    (kept,) = [line for line in err if "owner is unknown" in line]
    assert kept.startswith("dmpo-record: kept 4 folder(s)")
    for name, why in (("damaged", "no owner recorded"), ("other_boot", "recorded before a restart or on another machine"),
                      ("other_container", "recorded in another container"), ("other_host", "recorded on host")):
        assert f".{name}.recording-00000000 ({why}" in kept, kept
    assert len(err) == 3, err
