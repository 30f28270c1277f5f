"""Shared fixtures: small real LeRobotDatasets written to disk, and helpers to run LeRobot's CLIs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

VENV_BIN = Path(sys.executable).parent
TEST_ENV = {
    **os.environ,
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "TOKENIZERS_PARALLELISM": "false",
}

torch.set_num_threads(1)


# The longest files (measured: minutes each) start first, so the two xdist workers finish together
# (`make test` runs `pytest -n 2 --dist loadfile --no-loadscope-reorder`: files in this order).
_LONGEST_FIRST = ("test_demo.py", "test_lerobot_eval.py", "test_lerobot_train.py", "test_benchmark_smoke.py",
                  "test_distributed_bc.py", "test_torchrl_algos.py", "test_gpu_check.py", "test_multimodal.py",
                  "test_torchrl_finetune.py", "test_record.py", "test_cli.py", "test_startup.py",
                  "test_maniskill_vec.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same global RNG states (torch, numpy, random), whatever ran before
    it in this process (the suite runs in two pytest-xdist workers, so that order varies). Envs are
    seeded explicitly in the tests (``env.set_seed``): an unseeded gymnasium reset draws OS entropy."""
    import random

    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    yield


def write_reach_dataset(root: Path, *, n_episodes: int = 12, length: int = 40, image_size: int | None = None,
                        seed: int = 0) -> Path:
    """A 2-D point-reaching dataset: the expert moves towards one of two goals (chosen per episode).

    ``observation.state`` = (position, goal A, goal B) (6,), ``action`` = clipped step (2,), and with
    ``image_size`` an ``observation.images.top`` camera drawing the point and goals.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    if image_size:
        features["observation.images.top"] = {
            "dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channel"],
        }
    ds = LeRobotDataset.create(repo_id="local/reach", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        pos = rng.uniform(-1, 1, 2)
        goals = rng.uniform(-1, 1, (2, 2))
        goal = goals[rng.integers(2)]
        for _ in range(length):
            action = np.clip(goal - pos, -0.2, 0.2) / 0.2
            frame = {
                "observation.state": np.concatenate([pos, goals.ravel()]).astype(np.float32),
                "action": action.astype(np.float32),
                "task": "reach one of the goals",
            }
            if image_size:
                img = np.zeros((image_size, image_size, 3), dtype=np.uint8)
                for ch, p in ((0, pos), (1, goals[0]), (2, goals[1])):
                    ij = ((p + 1) / 2 * (image_size - 1)).astype(int).clip(0, image_size - 1)
                    img[max(ij[1] - 1, 0): ij[1] + 2, max(ij[0] - 1, 0): ij[0] + 2, ch] = 255
                frame["observation.images.top"] = img
            ds.add_frame(frame)
            pos = pos + 0.2 * action + rng.normal(0, 0.01, 2)
        ds.save_episode()
    ds.finalize()
    return root


def resample_path(path: np.ndarray, n: int = 32) -> np.ndarray:
    """A ``(T, D)`` path re-sampled at ``n`` equally spaced fractions of its duration."""
    t = np.linspace(0.0, 1.0, len(path))
    u = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(u, t, path[:, k]) for k in range(path.shape[1])], axis=1)


def path_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance between two time-normalised paths (episodes differ in length)."""
    return float(np.linalg.norm(resample_path(a) - resample_path(b), axis=1).mean())


def run_cli(args: list[str], *, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run a console script of the venv (e.g. ``lerobot-train``); fail with its output on error."""
    cmd = [str(VENV_BIN / args[0]), *args[1:]]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc


def train_losses(output: str) -> list[float]:
    """The ``loss:`` values of lerobot-train's periodic log lines, in order."""
    return [float(x) for x in re.findall(r"\bloss:([0-9.eE+-]+)", output)]


def lerobot_train(dataset_root: Path, output_dir: Path, *, steps: int, extra: list[str] = ()) -> subprocess.CompletedProcess:
    return run_cli([
        "lerobot-train", "--policy.type=dmpo", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--dataset.repo_id=local/reach", f"--dataset.root={dataset_root}", f"--output_dir={output_dir}",
        f"--steps={steps}", "--batch_size=32", f"--save_freq={steps}", "--log_freq=20",
        "--num_workers=0", "--trackio.enable=false", "--seed=0", "--policy.scheduler_warmup_steps=10", *extra,
    ])


@pytest.fixture(scope="session")
def reach_dataset(tmp_path_factory) -> Path:
    return write_reach_dataset(tmp_path_factory.mktemp("data") / "reach")


@pytest.fixture(scope="session")
def reach_image_dataset(tmp_path_factory) -> Path:
    return write_reach_dataset(tmp_path_factory.mktemp("data") / "reach_img", n_episodes=6, image_size=32)
