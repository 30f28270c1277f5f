"""The trainers' command lines as a user meets them (the real console scripts): ``--help`` shows every
option with its default, a wrong value is one line naming the flag with exit status 2, and the progress
bar keeps to its total."""

from __future__ import annotations

import re
import subprocess

import pytest
from conftest import TEST_ENV, VENV_BIN

TRAINERS = ("dmpo-finetune", "dmpo-qlearn")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(VENV_BIN / args[0]), *args[1:]], env=TEST_ENV, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("prog", TRAINERS)
def test_help_shows_every_option_with_its_default(prog):
    proc = _cli(prog, "--help")
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout.split("options:", 1)[1]
    # one block per option: from "  --name" to the next one
    blocks = re.split(r"\n  (?=--\w)", text)
    options = [b for b in blocks if b.startswith("--") and not b.startswith(("--help", "--config_path"))]
    assert len(options) >= 20
    missing = [b.split()[0] for b in options if "(default:" not in b]
    assert not missing, f"{prog} --help shows no default for {missing}"


@pytest.mark.parametrize(("prog", "args", "needle"), [
    ("dmpo-finetune", ["--total_env_steps=0"], "--total_env_steps must be >= 1, got 0"),
    ("dmpo-finetune", ["--algo=sac"], "--algo='sac' is unknown"),
    ("dmpo-finetune", ["--resume=maybe"], "resume"),
    ("dmpo-finetune", ["--task=toy_reach"], "--checkpoint is required"),
    ("dmpo-qlearn", ["--batch_size=0"], "--batch_size must be >= 1, got 0"),
])
def test_a_mistake_is_one_line_naming_the_flag_with_status_2(prog, args, needle, tmp_path):
    proc = _cli(prog, *args, f"--output_dir={tmp_path / 'run'}")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and needle in lines[0], lines


def test_progress_bar_never_passes_its_total():
    from torchrl_ext.training import progress_bar

    with progress_bar(total=128, initial=0, desc="t", unit="step", enabled=True) as bar:
        for n in (64, 64, 61):  # the third batch overshoots the budget by 61 env steps
            bar.advance(n)
        assert bar.n == 128 and bar.total == 128
