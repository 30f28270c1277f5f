"""Critics for the fine-tuning actors: ``V(obs)`` on the same normalised observation keys.

:func:`make_dmpo_critic` builds a :class:`~torchrl.modules.ValueOperator` for any actor of
:mod:`torchrl_ext.actors` (DMPO, DPPO, FPO): an MLP on the concatenated state vectors, or on a copy of
the policy's observation encoder when the policy sees images.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP, ValueOperator

__all__ = ["DMPOValueNetwork", "make_dmpo_critic"]


class DMPOValueNetwork(nn.Module):
    """State-value network ``V(obs)`` on the same (normalised) observation keys as the actor.

    State inputs (any history) are flattened and concatenated into an MLP; with ``encoder`` (e.g.
    a copy of the policy's observation encoder, required for images) the MLP runs on its embedding.
    ``forward(*obs)`` takes the tensors in ``keys`` order with any leading batch dims.
    """

    def __init__(
        self,
        feature_ndims: Sequence[int],
        in_dim: int,
        *,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.Tanh,
        encoder: nn.Module | None = None,
        encoder_keys: Sequence[str] | None = None,
    ):
        super().__init__()
        self.feature_ndims = list(feature_ndims)
        self.encoder = encoder
        self.encoder_keys = list(encoder_keys or [])
        self.mlp = MLP(in_features=in_dim, out_features=1, num_cells=list(hidden_sizes), activation_class=activation)
        for m in self.mlp.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, math.sqrt(2))
                nn.init.zeros_(m.bias)
        last = [m for m in self.mlp.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.orthogonal_(last.weight, 1.0)

    def forward(self, *obs: Tensor) -> Tensor:
        nd = self.feature_ndims[0]
        batch = obs[0].shape[: obs[0].ndim - nd]
        if self.encoder is None:
            x = torch.cat([o.reshape(*batch, -1) for o, _ in zip(obs, self.feature_ndims, strict=True)], -1)
        else:
            flat = {}
            for key, o, fnd in zip(self.encoder_keys, obs, self.feature_ndims, strict=True):
                o = o.reshape(-1, *o.shape[o.ndim - fnd:])
                flat[key] = o
            x = self.encoder(flat).reshape(*batch, -1)
        return self.mlp(x)


def make_dmpo_critic(
    actor,
    *,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: type[nn.Module] = nn.Tanh,
    use_policy_encoder: bool | None = None,
    value_key: NestedKey = "state_value",
) -> ValueOperator:
    """A :class:`~torchrl.modules.ValueOperator` ``V(obs) -> value_key`` for ``actor``'s observations.

    ``use_policy_encoder`` (default: only if the policy sees images) starts the critic from an
    independent *copy* of the pre-trained observation encoder (the actor's weights are untouched
    by the critic loss); otherwise the critic is an MLP on the concatenated state vectors.
    """
    cfg = actor.config
    images = bool(cfg.image_features)
    if use_policy_encoder is None:
        use_policy_encoder = images
    if images and not use_policy_encoder:
        raise ValueError("the policy sees images: the critic needs an image encoder (use_policy_encoder=True)")
    hist = 1 if cfg.n_obs_steps > 1 else 0
    ndims = [(3 if k in actor.image_keys else 1) + hist for k in actor.model_keys]
    if use_policy_encoder:
        encoder = copy.deepcopy(actor.model.encoder).requires_grad_(True)
        net = _PreparedEncoder(encoder, actor.model_keys, cfg.n_obs_steps)
        in_dim = actor.model.encoder.out_dim
        module = DMPOValueNetwork(ndims, in_dim, hidden_sizes=hidden_sizes, activation=activation,
                                  encoder=net, encoder_keys=actor.model_keys)
    else:
        in_dim = sum(int(cfg.input_features[k].shape[0]) * cfg.n_obs_steps for k in actor.model_keys)
        module = DMPOValueNetwork(ndims, in_dim, hidden_sizes=hidden_sizes, activation=activation)
    return ValueOperator(module, in_keys=list(actor.observation_keys), out_keys=[value_key])


class _PreparedEncoder(nn.Module):
    """Policy-encoder copy that accepts observations with or without the history axis."""

    def __init__(self, encoder: nn.Module, keys: Sequence[str], n_obs_steps: int):
        super().__init__()
        self.encoder, self.keys, self.n_obs_steps = encoder, list(keys), n_obs_steps

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        if self.n_obs_steps == 1:
            obs = {k: v.unsqueeze(1) for k, v in obs.items()}
        self.encoder.eval()
        return self.encoder(obs)
