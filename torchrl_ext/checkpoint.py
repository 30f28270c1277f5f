"""Checkpoints of the fine-tuning flow: LeRobot checkpoint in, actor, LeRobot checkpoint out.

* :func:`load_dmpo_checkpoint`: ``(policy, preprocessor, postprocessor)`` from a ``dmpo`` checkpoint
  folder or Hub id, with LeRobot's own loaders (``from_pretrained``, ``make_pre_post_processors``).
* :func:`save_lerobot_checkpoint`: the fine-tuned policy as a LeRobot checkpoint that
  ``lerobot-eval --policy.path=...`` and ``DMPOPolicy.from_pretrained`` load.

The run folder around these checkpoints (training state, atomic ``checkpoints/last``, resume) is
:mod:`torchrl_ext.training.run_dir`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from lerobot_dmpo.modeling_dmpo import DMPOPolicy

__all__ = ["load_dmpo_checkpoint", "read_config_json", "save_lerobot_checkpoint"]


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
