"""Plain (instantaneous-velocity) flow matching on the same path as MeanFlow.

Same conventions as :mod:`lerobot_dmpo.generative.meanflow`: ``z_t = (1 - t) a + t e``,
``v = e - a``. A velocity network with the MeanFlow signature ``u_fn(z, t, r)`` is a flow-matching
network when called with ``r = t`` (``h = 0``), so both heads share one network class.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .meanflow import MeanFlowLossConfig, VelocityFn, _bcast, interpolate, sample_times


def flow_matching_loss(
    u_fn: VelocityFn,
    action: Tensor,
    cfg: MeanFlowLossConfig,
    *,
    noise: Tensor | None = None,
    t: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Per-sample ``(B,)`` conditional flow-matching loss ``||u(z_t, t, t) - (e - a)||^2``."""
    if noise is None:
        noise = torch.randn(action.shape, device=action.device, dtype=action.dtype, generator=generator)
    if t is None:
        t, _ = sample_times(action.shape[0], cfg, device=action.device, dtype=action.dtype, generator=generator)
    z = interpolate(action, noise, t)
    return (u_fn(z, t, t) - (noise - action)).pow(2).flatten(1).sum(dim=1)


def euler_step(u_fn: VelocityFn, z: Tensor, t: float | Tensor, r: float | Tensor) -> Tensor:
    """One Euler step ``z_r = z_t - (t - r) u(z_t, t, t)`` with the instantaneous velocity."""
    b = z.shape[0]
    t_vec = torch.as_tensor(t, device=z.device, dtype=z.dtype).expand(b)
    r_vec = torch.as_tensor(r, device=z.device, dtype=z.dtype).expand(b)
    return z - _bcast(t_vec - r_vec, z) * u_fn(z, t_vec, t_vec)
