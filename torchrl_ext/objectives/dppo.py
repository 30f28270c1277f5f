"""DPPO: clipped PPO on the denoising chain of a diffusion policy (Ren et al., 2024).

The actor (:class:`~torchrl_ext.actors.DPPOActor`) makes every denoising transition a Gaussian with
std ``max(std_k, min_std)`` and fine-tunes the last ``ft_steps`` of them; the log-probability of a
decision is the sum of the fine-tuned transitions' log-densities given the stored chain, so the ratio is
``exp(sum_k log pi_theta(z_{k+1} | z_k) - sum_k log pi_old(z_{k+1} | z_k))``. Everything else is
:class:`~torchrl_ext.objectives.chain.ChainPPOLoss` (TorchRL's ClipPPOLoss conventions). No BC
regulariser: DPPO relies on the clipping and the minimum std alone.
"""

from __future__ import annotations

from ..actors import DPPOActor
from .chain import ChainPPOLoss

__all__ = ["DPPOLoss"]


class DPPOLoss(ChainPPOLoss):
    """Clipped PPO for a :class:`~torchrl_ext.actors.DPPOActor` (see the module docstring); keyword
    arguments are ClipPPOLoss's."""

    actor_class = DPPOActor
