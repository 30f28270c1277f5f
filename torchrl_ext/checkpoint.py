"""Checkpoints of the fine-tuning flow: LeRobot checkpoint in, actor, LeRobot checkpoint out.

* :func:`load_dmpo_checkpoint`: ``(policy, preprocessor, postprocessor)`` from a ``dmpo`` checkpoint
  folder or Hub id, with LeRobot's own loaders (``from_pretrained``, ``make_pre_post_processors``).
* :func:`save_lerobot_checkpoint`: the fine-tuned policy as a LeRobot checkpoint that
  ``lerobot-eval --policy.path=...`` and ``DMPOPolicy.from_pretrained`` load.
* :func:`save_training_checkpoint` / :func:`load_training_state`: ``checkpoints/<iteration>/`` with
  ``pretrained_model/`` and ``training_state.pt`` written completely before ``checkpoints/last``
  points at it (an interrupted save never leaves a half checkpoint behind ``last``). The training
  state holds only tensors, numbers, strings and containers and is read with
  ``torch.load(weights_only=True)``: no code runs when a shared state file is loaded.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import torch

from lerobot_dmpo.modeling_dmpo import DMPOPolicy

__all__ = [
    "load_dmpo_checkpoint",
    "load_training_state",
    "read_config_json",
    "save_lerobot_checkpoint",
    "save_training_checkpoint",
]


def read_config_json(pretrained: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a local ``pretrained_model/`` folder or a Hub repo id."""
    path = Path(pretrained)
    if path.is_dir():
        cfg_file = path / "config.json"
        if not cfg_file.is_file():
            raise FileNotFoundError(
                f"{path} has no config.json: pass a LeRobot `pretrained_model/` folder "
                "(e.g. OUTPUT_DIR/checkpoints/last/pretrained_model) or a Hub repo id"
            )
    elif path.exists():
        raise ValueError(f"{path} is a file; pass the checkpoint folder that contains config.json")
    else:
        from huggingface_hub import hf_hub_download

        try:
            cfg_file = Path(hf_hub_download(str(pretrained), "config.json"))
        except Exception as err:  # offline, missing repo, ...
            raise FileNotFoundError(
                f"{pretrained!r} is neither a local checkpoint folder nor a reachable Hub repo id ({err})"
            ) from err
    try:
        with open(cfg_file) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{cfg_file} is not valid JSON ({e}); the checkpoint is damaged") from e


def load_dmpo_checkpoint(
    pretrained: str | os.PathLike, *, device: str | torch.device = "cpu"
) -> tuple[DMPOPolicy, Any, Any]:
    """Load ``(policy, preprocessor, postprocessor)`` from a ``dmpo`` checkpoint folder or Hub id.

    The processors are the ones saved with the checkpoint, loaded with LeRobot's
    ``make_pre_post_processors`` with the device step pointed at ``device``, as ``lerobot-eval`` does.

    Raises:
        ValueError: the checkpoint is not a ``dmpo`` policy.
        FileNotFoundError: no checkpoint at that path / id.
    """
    raw = read_config_json(pretrained)
    if "type" not in raw:
        raise ValueError(f"the config.json of {pretrained} has no 'type' field; the checkpoint is damaged "
                         "(a dmpo checkpoint says \"type\": \"dmpo\")")
    ptype = raw.get("type")
    if ptype != "dmpo":
        raise ValueError(
            f"{pretrained} is a {ptype!r} policy checkpoint, not a 'dmpo' one; fine-tuning needs a "
            "checkpoint trained with `lerobot-train --policy.type=dmpo`"
        )
    from lerobot.policies.factory import make_pre_post_processors

    policy = DMPOPolicy.from_pretrained(str(pretrained))
    policy.to(device)
    overrides = {"device_processor": {"device": str(device)}}
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(pretrained), preprocessor_overrides=overrides
    )
    return policy, pre, post


def save_lerobot_checkpoint(actor, path: str | os.PathLike) -> Path:
    """Save an actor's policy as a LeRobot checkpoint (config, safetensors, processors).

    ``actor.prepare_for_saving()`` first puts the fine-tuned state into the policy (trained
    weights into the EMA copy, which LeRobot acts with; the sampler steps into
    ``num_inference_steps``), so the checkpoint samples the way it was fine-tuned.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    actor.prepare_for_saving()
    actor.policy.save_pretrained(path)
    if actor.preprocessor is not None:
        actor.preprocessor.save_pretrained(path)
    if actor.postprocessor is not None:
        actor.postprocessor.save_pretrained(path)
    return path


def save_training_checkpoint(out_dir: Path, iteration: int, actor, training_state: dict[str, Any]) -> Path:
    """Write ``checkpoints/<iteration>`` completely, then point ``checkpoints/last`` at it."""
    ckpt_root = Path(out_dir) / "checkpoints"
    final = ckpt_root / f"{iteration:06d}"
    tmp = ckpt_root / f".tmp_{iteration:06d}"
    if tmp.exists():
        shutil.rmtree(tmp)
    if hasattr(actor, "prepare_for_saving"):  # a checkpoint actor: a LeRobot checkpoint
        save_lerobot_checkpoint(actor, tmp / "pretrained_model")
    else:  # TorchRL's Gaussian baseline: its weights only (it is not a LeRobot policy)
        from safetensors.torch import save_file

        (tmp / "policy").mkdir(parents=True)
        save_file({k: v.detach().contiguous() for k, v in actor.state_dict().items()},
                  str(tmp / "policy" / "model.safetensors"))
    torch.save(training_state, tmp / "training_state.pt")
    if final.exists():  # the same iteration again (the final save after a periodic one)
        _point_last_at(ckpt_root, tmp.name)  # `last` is a complete checkpoint at every instant
        shutil.rmtree(final)
    os.replace(tmp, final)
    _point_last_at(ckpt_root, final.name)
    return final


def _point_last_at(ckpt_root: Path, name: str) -> None:
    """Atomically make ``checkpoints/last`` a symlink to ``name`` (a sibling folder)."""
    link_tmp = ckpt_root / ".last_tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(name, link_tmp)
    os.replace(link_tmp, ckpt_root / "last")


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
            "earlier checkpoints/<iteration> folder, or start a new run in another --output_dir"
        ) from e


def open_run_dir(output_dir: str | os.PathLike, *, resume: bool, what: str) -> tuple[Path, dict[str, Any] | None]:
    """The ``checkpoints/last`` folder of a training run in ``output_dir`` and, with ``resume``, its
    training state. Refuses to resume a run that does not exist and to start a new one over an existing
    run (``what`` names the kind of run in that error, e.g. ``"fine-tuning"``)."""
    out_dir = Path(output_dir)
    last = out_dir / "checkpoints" / "last"
    if resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume=true but {last} does not exist; nothing to resume in {out_dir}")
        return last, load_training_state(last / "training_state.pt")
    if last.exists():
        raise FileExistsError(f"{out_dir} already holds a {what} run; pass --resume=true to continue it or choose "
                              "another --output_dir")
    return last, None
