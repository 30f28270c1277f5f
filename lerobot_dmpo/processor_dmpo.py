"""Pre/post-processing pipelines of the ``dmpo`` policy (saved with every checkpoint)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_pre_post_processors

from .configuration_dmpo import DMPOConfig


def make_dmpo_pre_post_processors(
    config: DMPOConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalise inputs; unnormalise actions -> cpu.

    Every feature type ``dmpo`` accepts (VISUAL, STATE, ENV, ACTION) is in the config's
    ``normalization_mapping``, so nothing passes through unnormalised by accident. The RL
    fine-tuning loop uses these same pipelines.
    """
    return make_default_pre_post_processors(config, dataset_stats)
