"""Small helpers to build a throw-away ``dmpo`` policy without a dataset (tests, smoke runs)."""

from __future__ import annotations

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from lerobot_dmpo.processor_dmpo import make_dmpo_pre_post_processors

__all__ = ["tiny_dmpo_policy"]


def tiny_dmpo_policy(
    state_dim: int = 4,
    action_dim: int = 2,
    *,
    state_low: float | torch.Tensor = -1.0,
    state_high: float | torch.Tensor = 1.0,
    action_low: float | torch.Tensor = -1.0,
    action_high: float | torch.Tensor = 1.0,
    seed: int | None = 0,
    **config_kwargs,
):
    """``(policy, preprocessor, postprocessor)`` of a small randomly initialised state-only policy,
    with min/max normalisation stats given directly (``config_kwargs`` go to :class:`DMPOConfig`)."""
    if seed is not None:
        torch.manual_seed(seed)
    kwargs = {"hidden_dim": 64, "num_blocks": 1, "n_obs_steps": 1, "horizon": 4, "n_action_steps": 2, "device": "cpu",
              "state_embed_dim": 32, "time_embed_dim": 16, **config_kwargs}
    cfg = DMPOConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        **kwargs,
    )

    def _vec(v, d):
        return torch.as_tensor(v, dtype=torch.float32).expand(d).clone()

    stats = {
        "observation.state": {"min": _vec(state_low, state_dim), "max": _vec(state_high, state_dim)},
        "action": {"min": _vec(action_low, action_dim), "max": _vec(action_high, action_dim)},
    }
    pre, post = make_dmpo_pre_post_processors(cfg, stats)
    return DMPOPolicy(cfg), pre, post
