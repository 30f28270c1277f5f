"""The run folder every trainer shares (``torchrl_ext.training.RunDir``), on its own: resume keeps exactly
the rows up to its checkpoint, a new run clears what a run killed before its first checkpoint left, and
checkpoints are complete before ``last`` points at them."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import torch
from safetensors.torch import load_file

from torchrl_ext.training import RunDir


@dataclass
class _Cfg:
    output_dir: str
    resume: bool = False
    total: int = 3


def _open(tmp_path, **kw) -> RunDir:
    return RunDir.open(_Cfg(str(tmp_path / "run"), **kw), prog="t", config_name="t_config.json", step_key="step")


def test_resume_keeps_the_rows_up_to_its_checkpoint_and_drops_a_line_cut_short(tmp_path):
    rd = _open(tmp_path)
    net = torch.nn.Linear(2, 1)
    for step in (1, 2):
        rd.log({"step": step, "loss": float(step)})
    ckpt = rd.save(2, net, {"note": "x"}, tensors={"extra.safetensors": {"a/b": torch.arange(3)}})
    rd.log({"step": 3, "loss": 3.0})
    rd.log({"step": 3, "final": True})
    with open(rd.metrics_file, "a") as f:
        f.write('{"step": 4, "lo')  # killed while writing
    assert (rd.last.resolve() == ckpt) and load_file(ckpt / "extra.safetensors")["a/b"].tolist() == [0, 1, 2]
    resumed = _open(tmp_path, resume=True, total=5)
    assert resumed.step == 2 and resumed.state["note"] == "x"
    assert [r["step"] for r in resumed.rows()] == [1, 2]
    assert json.loads((tmp_path / "run" / "t_config.json").read_text())["total"] == 5  # the override kept
    assert torch.equal(resumed.load_tensors("extra.safetensors")["a/b"], torch.arange(3))
    with pytest.raises(FileNotFoundError, match="missing.safetensors is missing"):
        resumed.load_tensors("missing.safetensors")


def test_a_new_run_refuses_a_folder_with_a_checkpoint_and_clears_one_without(tmp_path, capsys):
    rd = _open(tmp_path)
    rd.log({"step": 1})
    (rd.path / "checkpoints" / ".tmp_000001").mkdir(parents=True)  # killed inside its first save
    again = _open(tmp_path)
    assert again.rows() == [] and not (rd.path / "checkpoints" / ".tmp_000001").exists()
    assert "stopped before its first checkpoint" in capsys.readouterr().err
    again.save(1, torch.nn.Linear(2, 1), {})
    with pytest.raises(FileExistsError, match="--resume=true"):
        _open(tmp_path)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        RunDir.open(_Cfg(str(tmp_path / "other"), resume=True), prog="t", config_name="c.json", step_key="step")
