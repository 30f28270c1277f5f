"""Clipped PPO on a stochastic sampling chain (DMPO, DPPO): what both losses share.

:class:`ChainPPOLoss` *is* a :class:`~torchrl.objectives.ClipPPOLoss` (value estimator, reductions,
validity masks, ``clip_fraction``, ``kl_approx``, ``ESS``, ``explained_variance``, ...) whose policy
ratio comes from :meth:`~torchrl_ext.actors.ChainActor.get_dist` on the stored noise and chain. It adds
the stored-noise and chain keys to ``_AcceptedKeys`` (``set_keys(noise=..., chain=...)`` renames them
for the loss *and* the actor, which reads them in ``get_dist``), ``approx_kl`` (CleanRL's
``mean((r - 1) - log r)``: non-negative, low variance, for target-KL early stopping; TorchRL's
``kl_approx`` is the plain ``mean(-log r)``) and a check that refuses NaN / inf advantages.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss

from ..actors import CHAIN_KEY, NOISE_KEY, ChainActor

__all__ = ["ChainPPOLoss"]


class ChainPPOLoss(ClipPPOLoss):
    """Clipped PPO for a :class:`~torchrl_ext.actors.ChainActor` (see the module docstring).

    Args:
        actor_network: the chain actor (its class must be ``actor_class``).
        critic_network: value operator (e.g. :func:`torchrl_ext.critics.make_dmpo_critic`).
        **kwargs: everything :class:`~torchrl.objectives.ClipPPOLoss` accepts.

    Raises:
        ValueError: at forward, if the advantage contains NaN / inf values (masked-out rows excepted).
    """

    actor_class: type = ChainActor

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys plus ``noise`` (the chain's initial noise ``e``) and ``chain`` (its stored
        intermediate states), both written by the actor at collection time."""

        noise: NestedKey = NOISE_KEY
        chain: NestedKey = CHAIN_KEY

    default_keys = _AcceptedKeys

    def __init__(self, actor_network: ChainActor, critic_network=None, **kwargs):
        if not isinstance(actor_network, self.actor_class):
            raise TypeError(
                f"{type(self).__name__} needs a torchrl_ext.actors.{self.actor_class.__name__}, got "
                f"{type(actor_network).__name__}"
            )
        if kwargs.get("delay_actor"):
            raise ValueError(f"delay_actor is not supported by {type(self).__name__}")
        super().__init__(actor_network, critic_network, **kwargs)
        self.set_keys(noise=actor_network.noise_key, chain=actor_network.chain_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        try:
            actor = self.actor_network
        except AttributeError:  # during ClipPPOLoss.__init__, before the actor is registered
            actor = None
        if isinstance(actor, ChainActor):
            actor.set_keys(noise=self.tensor_keys.noise, chain=self.tensor_keys.chain)
        super()._forward_value_estimator_keys(**kwargs)

    def _set_in_keys(self):
        super()._set_in_keys()
        extra = [self.tensor_keys.noise] + ([self.tensor_keys.chain] if self.actor_network.num_steps > 1 else [])
        self._in_keys = list(dict.fromkeys([*self._in_keys, *extra]))

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = list(super().out_keys) + ["approx_kl"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _valid_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        mask = None
        for key in self._loss_mask_keys():
            m = tensordict.get(key, None)
            if m is not None:
                m = m.reshape(tensordict.batch_size) if m.numel() == tensordict.batch_size.numel() else m
                mask = m if mask is None else mask & m
        return mask

    def _check_advantage(self, tensordict: TensorDictBase) -> None:
        for name in ("advantage", "value_target"):
            key = getattr(self.tensor_keys, name)
            x = tensordict.get(key, None)
            if x is None:
                continue
            bad = ~torch.isfinite(x)
            mask = self._valid_mask(tensordict)
            if mask is not None and mask.shape == bad.shape[: mask.ndim]:
                bad = bad & mask.reshape(*mask.shape, *([1] * (bad.ndim - mask.ndim)))
            if bad.any():
                raise ValueError(
                    f"the {name} ({key!r}) contains {int(bad.sum())} NaN/inf values out of {bad.numel()}; "
                    "check the rewards and the critic (NaN observations or exploding values) before the PPO update"
                )

    def _log_weight(self, tensordict, adv_shape):
        log_weight, dist, kl_approx, log_is_weight = super()._log_weight(tensordict, adv_shape)
        with torch.no_grad():
            lw = log_weight.detach()
            k3 = (lw.exp() - 1) - lw  # CleanRL's approx_kl: non-negative, low variance
            mask = self._valid_mask(tensordict)
            if mask is not None and mask.numel() == k3.numel():
                self._approx_kl = k3.reshape(mask.shape)[mask].mean()
            else:
                self._approx_kl = k3.mean()
        return log_weight, dist, kl_approx, log_is_weight

    def _advantage_ready(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the advantage first when it is missing (so it can be checked), as ClipPPOLoss would."""
        if (
            tensordict.get(self.tensor_keys.advantage, None) is None
            and self.critic_network is not None
            and self.advantage_norm is None  # ClipPPOLoss updates the norm when it computes the advantage
        ):
            tensordict = tensordict.clone(False)
            self.value_estimator(
                tensordict,
                params=self._cached_critic_network_params_detached,
                target_params=self.target_critic_network_params,
            )
        self._check_advantage(tensordict)
        return tensordict

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self._advantage_ready(tensordict)
        td_out = super().forward(tensordict)
        td_out.set("approx_kl", self._approx_kl)
        return td_out
