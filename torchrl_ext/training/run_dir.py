"""The folder of one training run, kept the same way by every trainer (``dmpo-finetune``, ``dmpo-qlearn``)::

    <output_dir>/
      <config_name>             the run's options; rewritten by every resume, with its overrides
      metrics.jsonl             one JSON row per logged step
      checkpoints/<step>/       pretrained_model/ (LeRobot) or policy/ (TorchRL weights), training_state.pt,
                                and the trainer's tensor files (*.safetensors, e.g. the replay buffer)
      checkpoints/last          -> the last complete checkpoint, switched atomically
      curve.png, summary.json

Nothing in a run folder runs code when it is loaded: ``training_state.pt`` is read with
``torch.load(weights_only=True)`` (tensors, numbers, strings, containers) and every other tensor file is
safetensors. A checkpoint is written completely in a hidden folder before ``last`` points at it, so a
kill at any instant leaves ``last`` complete; a resumed run first drops the metric rows logged after that
checkpoint, and a new run in a folder whose earlier run died before its first checkpoint removes that
run's leftovers (saying so), so no stale row survives either way.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

__all__ = ["RunDir", "load_training_state"]

_LEFTOVERS = ("metrics.jsonl", "summary.json", "curve.png")


def load_training_state(state_file: Path) -> dict[str, Any]:
    """Read ``training_state.pt`` with ``weights_only=True`` (tensors and plain containers only)."""
    try:
        return torch.load(state_file, weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(
            f"{state_file} holds objects other than tensors and plain containers and was refused "
            f"(loading it could run code): {str(e).splitlines()[0]}. Only load training states this "
            "package wrote; start a new run from the pretrained_model/ folder instead"
        ) from e
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(
            f"cannot read {state_file} ({e}); the checkpoint is damaged: point its checkpoints/last at an "
            "earlier checkpoints/<step> folder, or start a new run in another --output_dir"
        ) from e


def _point_last_at(ckpt_root: Path, name: str) -> None:
    """Atomically make ``checkpoints/last`` a symlink to ``name`` (a sibling folder)."""
    link_tmp = ckpt_root / ".last_tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(name, link_tmp)
    os.replace(link_tmp, ckpt_root / "last")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class RunDir:
    """One run's folder (see the module docstring): opened new or resumed with :meth:`open`, then
    :meth:`log` rows, :meth:`save` checkpoints, :meth:`write_summary`.

    ``step_key`` names the counter the trainer checkpoints at (``"iteration"``, ``"grad_steps"``): the
    metric rows carry it, and a resume keeps the rows up to the checkpoint's value. ``history`` is a dict
    saved with every checkpoint (evaluations, the accumulated ``wall_s``); ``state`` the resumed training
    state (``None`` for a new run)."""

    def __init__(self, output_dir: str | os.PathLike, *, prog: str, config_name: str, step_key: str):
        self.path = Path(output_dir)
        self.prog, self.config_name, self.step_key = prog, config_name, step_key
        self.metrics_file = self.path / "metrics.jsonl"
        self.state: dict[str, Any] | None = None
        self.config: dict[str, Any] = {}
        self.history: dict[str, Any] = {}
        self._t0 = time.perf_counter()
        self._wall_before = 0.0

    @property
    def last(self) -> Path:
        return self.path / "checkpoints" / "last"

    @classmethod
    def open(cls, cfg, *, prog: str, config_name: str, step_key: str) -> RunDir:
        """Resume the run in ``cfg.output_dir`` (``cfg.resume``) or start a new one there.

        Refuses to resume where there is no checkpoint and to start over a run that has one (naming the
        flag to pass). Writes ``cfg`` to ``<config_name>`` either way, so a later plain ``--resume=true``
        continues with the options of the latest session."""
        run = cls(cfg.output_dir, prog=prog, config_name=config_name, step_key=step_key)
        if cfg.resume:
            if not run.last.exists():
                raise FileNotFoundError(f"--resume=true but {run.last} does not exist; nothing to resume in "
                                        f"{run.path}")
            run.state = load_training_state(run.last / "training_state.pt")
            run.history = dict(run.state.get("history", {}))
            run._wall_before = float(run.history.get("wall_s", 0.0))
            run._truncate_metrics(int(run.state[step_key]))
        else:
            if run.last.exists():
                raise FileExistsError(f"{run.path} already holds a {prog} run; pass --resume=true to continue it "
                                      "or choose another --output_dir")
            run._remove_leftovers()
        run.path.mkdir(parents=True, exist_ok=True)
        run.config = dataclasses.asdict(cfg)
        _write_atomic(run.path / config_name, json.dumps(run.config, indent=2))
        return run

    @property
    def step(self) -> int:
        """The resumed checkpoint's counter (0 for a new run)."""
        return int(self.state[self.step_key]) if self.state is not None else 0

    # -- metrics ------------------------------------------------------------------------------
    def log(self, row: dict[str, Any]) -> None:
        """Append one metrics row (it must carry ``step_key``)."""
        with open(self.metrics_file, "a") as f:
            f.write(json.dumps(row) + "\n")

    def rows(self) -> list[dict[str, Any]]:
        """The logged rows; a last line cut short (a kill while it was written) is dropped."""
        if not self.metrics_file.is_file():
            return []
        lines = [line for line in self.metrics_file.read_text().splitlines() if line.strip()]
        rows = []
        for i, line in enumerate(lines):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                if i < len(lines) - 1:
                    raise ValueError(f"{self.metrics_file} line {i + 1} is not JSON ({e}); the file is damaged") from e
        return rows

    def wall(self) -> float:
        """Seconds of this run, evaluations included, summed over resumed sessions (kept in ``history``)."""
        self.history["wall_s"] = self._wall_before + time.perf_counter() - self._t0
        return self.history["wall_s"]

    def _truncate_metrics(self, step: int) -> None:
        """Drop the rows logged after the checkpoint a run resumes from, and the old final row."""
        kept = [r for r in self.rows() if r.get(self.step_key, 0) <= step and not r.get("final")]
        if self.metrics_file.exists():
            _write_atomic(self.metrics_file, "".join(json.dumps(r) + "\n" for r in kept))

    def _remove_leftovers(self) -> None:
        """A new run where an earlier one died before its first checkpoint: remove what that one wrote."""
        found = [self.path / n for n in _LEFTOVERS if (self.path / n).exists()]
        ckpts = self.path / "checkpoints"
        if ckpts.is_dir():
            found += [p for p in ckpts.iterdir() if p.name.startswith(".")]
        if not found:
            return
        rows = len(self.rows())
        for p in found:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        print(f"{self.prog}: {self.path} held an earlier run that stopped before its first checkpoint; removed "
              f"{', '.join(sorted(p.name for p in found))} ({rows} metric rows)", file=sys.stderr)

    # -- checkpoints --------------------------------------------------------------------------
    def save(self, step: int, actor, state: dict[str, Any], *,
             tensors: dict[str, dict[str, torch.Tensor]] | None = None) -> Path:
        """Write ``checkpoints/<step>`` completely, then point ``last`` at it.

        ``actor``: a checkpoint actor (``prepare_for_saving``: saved as a LeRobot ``pretrained_model/``) or
        any module (its ``state_dict`` as ``policy/model.safetensors``). ``state``: the trainer's training
        state (tensors and plain containers); ``step_key``, ``history``, ``config`` (the options the run was
        opened with) and the torch RNG state are added.
        ``tensors``: extra safetensors files (``{file name: {key: tensor}}``)."""
        from safetensors.torch import save_file

        from ..checkpoint import save_lerobot_checkpoint

        self.wall()
        ckpt_root = self.path / "checkpoints"
        final, tmp = ckpt_root / f"{step:06d}", ckpt_root / f".tmp_{step:06d}"
        if tmp.exists():
            shutil.rmtree(tmp)
        if hasattr(actor, "prepare_for_saving"):
            save_lerobot_checkpoint(actor, tmp / "pretrained_model")
        else:  # a TorchRL module that is not a LeRobot policy: its weights only
            (tmp / "policy").mkdir(parents=True)
            save_file({k: v.detach().contiguous() for k, v in actor.state_dict().items()},
                      str(tmp / "policy" / "model.safetensors"))
        for name, flat in (tensors or {}).items():
            save_file({k: v.detach().contiguous().cpu() for k, v in flat.items()}, str(tmp / name))
        full = {**state, self.step_key: step, "history": self.history, "config": self.config,
                "torch_rng": torch.get_rng_state()}
        torch.save(full, tmp / "training_state.pt")
        if final.exists():  # the same step again (the final save after a periodic one)
            _point_last_at(ckpt_root, tmp.name)  # `last` is a complete checkpoint at every instant
            shutil.rmtree(final)
        os.replace(tmp, final)
        _point_last_at(ckpt_root, final.name)
        return final

    def load_tensors(self, name: str) -> dict[str, torch.Tensor]:
        """A safetensors file of the resumed checkpoint (see :meth:`save`), with an error naming it."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = self.last / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: the checkpoint {self.last.resolve().name} was written by "
                                    f"another version of {self.prog} or is incomplete; resume from an earlier "
                                    "checkpoints/<step> (point checkpoints/last at it) or start a new run")
        try:
            return load_file(str(path))
        except (SafetensorError, OSError) as e:
            raise ValueError(f"cannot read {path} ({e}); the checkpoint is damaged") from e

    def write_summary(self, summary: dict[str, Any]) -> None:
        _write_atomic(self.path / "summary.json", json.dumps(summary, indent=2))
