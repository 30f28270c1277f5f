"""FPO: PPO for flow-matching policies with a ratio built from conditional flow-matching losses.

Flow Policy Optimization (McAllister et al., 2025) replaces the intractable likelihood ratio of a flow
policy by ``r = exp(L_old - L_new)``, where ``L`` is the conditional flow-matching loss of the taken
action chunk ``x`` at ``N`` stored draws ``(tau_i, eps_i)`` (lower loss = the policy puts more mass near
``x``). :class:`~torchrl_ext.actors.FPOActor` stores the draws and ``L_old`` at collection time.

``ratio_mode``:

* ``"mean"`` (FPO's estimator): ``log r = mean_i (L_old_i - L_new_i)``, one ratio per decision;
* ``"per_draw"``: ``log r_i = L_old_i - L_new_i``, one clipped surrogate per draw, averaged.

``cfm_reduction`` sets the scale of ``L`` over the ``D = horizon x action_dim`` elements of a chunk:

* ``"sum"`` (default): the squared error summed over the chunk's elements, as in the flow-matching bound on
  the chunk's log-likelihood (a sum over its elements), so ``log r`` grows with ``D`` as a log-likelihood
  ratio does;
* ``"mean"``: averaged over the elements (FPO's reference code, written for single low-dimensional actions).
  For action chunks it shrinks ``log r`` by ``D`` (36 for the default 9 x 4 chunk of FetchPickAndPlace):
  the ratio then barely moves while the flow does, so neither the clip nor the target-KL stop limits an
  update. On FetchPickAndPlace-v4 this let FPO fall from 86% to 20% success; summed, the same run went to
  88% (README, "DMPO beside the methods it is compared with").

Everything else is TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` (value estimator, reductions,
masks, ``clip_fraction``, ``ESS``, ``explained_variance``). A flow policy has no tractable entropy, so
``entropy_bonus`` is off. Extra outputs: ``approx_kl`` (``mean((r - 1) - log r)``, for target-KL early
stopping) and ``cfm_loss`` (mean ``L_new``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss

from ..actors import FPO_CHUNK_KEY, FPO_EPS_KEY, FPO_LOSS_KEY, FPO_TAU_KEY, FPOActor

__all__ = ["FPOLoss"]

RATIO_MODES = ("mean", "per_draw")
CFM_REDUCTIONS = ("sum", "mean")


class FPOLoss(ClipPPOLoss):
    """Clipped FPO objective for an :class:`~torchrl_ext.actors.FPOActor` (see the module docstring).

    Keyword Args:
        ratio_mode: ``"mean"`` or ``"per_draw"``.
        cfm_reduction: ``"sum"`` or ``"mean"`` over a chunk's elements.
        **kwargs: ClipPPOLoss's (``clip_epsilon``, ``critic_coeff``, ``loss_critic_type``,
            ``normalize_advantage``, ``reduction``, ...); ``entropy_bonus`` must stay off.
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys plus the FPO draws stored by the actor: ``chunk`` (the sampled chunk),
        ``tau``, ``eps`` and ``cfm_loss`` (``L_old``)."""

        chunk: NestedKey = FPO_CHUNK_KEY
        tau: NestedKey = FPO_TAU_KEY
        eps: NestedKey = FPO_EPS_KEY
        cfm_loss: NestedKey = FPO_LOSS_KEY

    default_keys = _AcceptedKeys

    def __init__(self, actor_network: FPOActor, critic_network=None, *, ratio_mode: str = "mean",
                 cfm_reduction: str = "sum", **kwargs):
        if not isinstance(actor_network, FPOActor):
            raise TypeError(f"FPOLoss needs a torchrl_ext.actors.FPOActor, got {type(actor_network).__name__}")
        if ratio_mode not in RATIO_MODES:
            raise ValueError(f"ratio_mode={ratio_mode!r} is unknown; choose one of {RATIO_MODES}")
        if cfm_reduction not in CFM_REDUCTIONS:
            raise ValueError(f"cfm_reduction={cfm_reduction!r} is unknown; choose one of {CFM_REDUCTIONS}")
        if kwargs.get("entropy_bonus") or kwargs.get("entropy_coeff"):
            raise ValueError("FPO has no tractable entropy: leave entropy_bonus / entropy_coeff unset")
        if kwargs.get("delay_actor"):
            raise ValueError("delay_actor is not supported by FPOLoss")
        kwargs["entropy_bonus"] = False
        super().__init__(actor_network, critic_network, **kwargs)
        self.ratio_mode = ratio_mode
        self.cfm_reduction = cfm_reduction
        self.set_keys(chunk=actor_network.chunk_key, tau=actor_network.tau_key, eps=actor_network.eps_key,
                      cfm_loss=actor_network.cfm_loss_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        try:
            actor = self.actor_network
        except AttributeError:  # during ClipPPOLoss.__init__
            actor = None
        if isinstance(actor, FPOActor):
            actor.set_keys(chunk=self.tensor_keys.chunk, tau=self.tensor_keys.tau, eps=self.tensor_keys.eps,
                           cfm_loss=self.tensor_keys.cfm_loss)
        super()._forward_value_estimator_keys(**kwargs)

    def _set_in_keys(self):
        super()._set_in_keys()
        keys = [k for k in self._in_keys if k != self.tensor_keys.sample_log_prob]  # FPO stores no log-prob
        tk = self.tensor_keys
        self._in_keys = list(dict.fromkeys([*keys, tk.chunk, tk.tau, tk.eps, tk.cfm_loss]))

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = list(super().out_keys) + ["approx_kl", "cfm_loss"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _get(self, tensordict: TensorDictBase, name: str) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        x = tensordict.get(key, None)
        if x is None:
            raise KeyError(f"FPOLoss needs {key!r} ({name}) that FPOActor stores at collection time; collect with it")
        if x.requires_grad:
            raise RuntimeError(f"the stored {key!r} requires grad")
        return x

    def _log_weight(self, tensordict, adv_shape):
        actor: FPOActor = self.actor_network
        chunk, tau, eps, old = (self._get(tensordict, n) for n in ("chunk", "tau", "eps", "cfm_loss"))
        ctx = (self.actor_network_params.to_module(actor, preserve_module_state=False) if self.functional
               else contextlib.nullcontext())
        with ctx:
            obs, batch = actor.observations(tensordict)
            d = tau.shape[-1]
            new = actor.cfm_losses(obs, chunk.reshape(-1, *chunk.shape[len(batch):]), tau.reshape(-1, d),
                                   eps.reshape(-1, d, *eps.shape[len(batch) + 1:])).reshape(*batch, d)
        diff = old - new  # the actor's losses are means over the chunk's elements
        if self.cfm_reduction == "sum":
            diff = diff * chunk.shape[len(batch):].numel()
        log_weight = diff.mean(-1, keepdim=True) if self.ratio_mode == "mean" else diff.unsqueeze(-1)
        with torch.no_grad():
            lw = log_weight.detach()
            self._approx_kl = ((lw.exp() - 1) - lw).mean()
            self._cfm_loss = new.detach().mean()
        kl_approx = -log_weight.detach()
        return log_weight, None, kl_approx, None

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td_out = super().forward(tensordict)
        td_out.set("approx_kl", self._approx_kl)
        td_out.set("cfm_loss", self._cfm_loss)
        return td_out
