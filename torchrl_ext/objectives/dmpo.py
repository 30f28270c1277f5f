"""DMPO fine-tuning loss: TorchRL's clipped PPO + a BC regulariser to the frozen pre-trained policy.

``DMPOLoss`` is a :class:`~torchrl_ext.objectives.chain.ChainPPOLoss` (itself a
:class:`~torchrl.objectives.ClipPPOLoss`: same ``_AcceptedKeys`` / ``set_keys``, value estimator,
reductions, validity masks, ``clip_fraction``, ``kl_approx``, ``ESS``, ``explained_variance``, ...): the
policy ratio comes from :meth:`DMPOActor.get_dist` evaluated on the stored noise / chain. It adds:

* ``loss_bc = lambda_BC(n) * ||a_theta(obs, e=0) - a_ref(obs, e=0)||^2`` (summed over the chunk,
  reduced over the batch like the other ``loss_*`` terms, masks respected), where ``a_ref`` is a
  frozen copy of the network taken when the loss is built (the pre-trained policy) and
  ``lambda_BC(n)`` follows a :class:`BCSchedule` advanced by :meth:`DMPOLoss.step_schedule`;
* optionally ``loss_dispersive = dispersive_coeff * L_disp`` on the features of the ``a_theta``
  pass (observation embedding or hooked velocity blocks), a batch statistic (always a scalar).

The total loss is the sum of the ``loss_*`` entries of the output, as for every TorchRL loss.
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torch import nn

from lerobot_dmpo.generative.dispersive import DISPERSIVE_VARIANTS, FeatureCapture, dispersive_loss
from lerobot_dmpo.nn.velocity import select_blocks

from ..actors import DMPOActor
from .chain import ChainPPOLoss

__all__ = ["BCSchedule", "DMPOLoss"]

SCHEDULES = ("constant", "linear", "exponential")


@dataclass
class BCSchedule:
    """``lambda_BC(n)`` for the BC regulariser, ``n`` = number of :meth:`DMPOLoss.step_schedule` calls.

    * ``constant``: ``initial``.
    * ``linear``: from ``initial`` to ``final`` over ``num_steps``, then ``final``.
    * ``exponential``: ``final + (initial - final) * rate ** n``.
    """

    kind: str = "constant"
    initial: float = 0.1
    final: float = 0.0
    num_steps: int = 100
    rate: float = 0.97

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise ValueError(f"BC schedule {self.kind!r} is unknown; choose one of {SCHEDULES}")
        if self.initial < 0 or self.final < 0:
            raise ValueError(f"BC coefficients must be >= 0, got initial={self.initial}, final={self.final}")
        if self.kind == "linear" and self.num_steps < 1:
            raise ValueError(f"linear BC schedule needs num_steps >= 1, got {self.num_steps}")
        if self.kind == "exponential" and not 0.0 < self.rate <= 1.0:
            raise ValueError(f"exponential BC schedule needs 0 < rate <= 1, got {self.rate}")

    def __call__(self, n: int) -> float:
        if self.kind == "constant":
            return float(self.initial)
        if self.kind == "linear":
            frac = min(n / self.num_steps, 1.0)
            return float(self.initial + (self.final - self.initial) * frac)
        return float(self.final + (self.initial - self.final) * self.rate**n)


class DMPOLoss(ChainPPOLoss):
    """Clipped PPO for a :class:`~torchrl_ext.actors.DMPOActor` plus BC and dispersive regularisers.

    Args:
        actor_network: the :class:`DMPOActor` (anything else raises).
        critic_network: value operator (e.g. :func:`torchrl_ext.critics.make_dmpo_critic`).

    Keyword Args:
        bc_schedule: a :class:`BCSchedule` or a float (constant ``lambda_BC``). Default 0.1 constant.
            ``0`` disables the term (``loss_bc`` is then an exact zero and costs nothing).
        reference_network: the frozen model ``a_ref`` (default: a deep copy of
            ``actor_network.model`` taken now, i.e. the pre-trained weights). Saved in the
            loss ``state_dict`` so a resumed run keeps regularising towards the original policy.
        dispersive_coeff: weight of the dispersive term (0: off, the default).
        dispersive_variant / dispersive_layer / dispersive_tau / dispersive_margin: as in the BC
            config (defaults: the checkpoint config's, ``infonce_l2`` / ``obs_embedding`` if it
            had none).
        **kwargs: everything :class:`~torchrl.objectives.ClipPPOLoss` accepts (``clip_epsilon``,
            ``entropy_coeff``, ``critic_coeff``, ``loss_critic_type``, ``normalize_advantage``,
            ``reduction``, ``clip_value``, ``functional``, ...).

    Output keys: those of ClipPPOLoss plus ``approx_kl`` (CleanRL's ``mean((r - 1) - log r)``, a
    non-negative, low-variance estimate of ``KL(pi_old || pi)`` for target-KL early stopping;
    TorchRL's ``kl_approx`` is the plain ``mean(-log r)``), ``loss_bc``, ``bc_coeff``, ``bc_mse``
    (unweighted, batch mean) and ``loss_dispersive`` (0 while ``dispersive_coeff`` is 0).

    Raises:
        ValueError: at forward, if the advantage contains NaN / inf values (masked-out rows excepted).
    """

    _schedulable_buffers = frozenset({"bc_coeff", "dispersive_coeff"})
    actor_class = DMPOActor

    def __init__(
        self,
        actor_network: DMPOActor,
        critic_network: nn.Module | None = None,
        *,
        bc_schedule: BCSchedule | float = 0.1,
        reference_network: nn.Module | None = None,
        dispersive_coeff: float = 0.0,
        dispersive_variant: str | None = None,
        dispersive_layer: str | None = None,
        dispersive_tau: float | None = None,
        dispersive_margin: float | None = None,
        **kwargs,
    ):
        super().__init__(actor_network, critic_network, **kwargs)
        if not isinstance(bc_schedule, BCSchedule):
            bc_schedule = BCSchedule("constant", initial=float(bc_schedule))
        self.bc_schedule = bc_schedule
        device = self.clip_epsilon.device
        self.register_buffer("bc_coeff", torch.tensor(bc_schedule(0), device=device))
        self.register_buffer("bc_schedule_step", torch.zeros((), dtype=torch.long, device=device))
        self.register_buffer("dispersive_coeff", torch.tensor(float(dispersive_coeff), device=device))

        ref = reference_network if reference_network is not None else copy.deepcopy(actor_network.model)
        self.reference_network = ref.requires_grad_(False).eval()

        cfg = actor_network.config
        variant = dispersive_variant or (cfg.dispersive_variant if cfg.dispersive_variant != "none" else "infonce_l2")
        if variant not in DISPERSIVE_VARIANTS:
            raise ValueError(f"dispersive_variant {variant!r} is unknown; choose one of {DISPERSIVE_VARIANTS}")
        layer = dispersive_layer or (cfg.dispersive_layer if cfg.dispersive_variant != "none" else "obs_embedding")
        self.dispersive_variant, self.dispersive_layer = variant, layer
        self.dispersive_tau = cfg.dispersive_tau if dispersive_tau is None else dispersive_tau
        self.dispersive_margin = cfg.dispersive_margin if dispersive_margin is None else dispersive_margin
        # Hooks are registered only inside `capture()`, so building them costs nothing while the
        # (schedulable) coefficient is 0.
        self._capture = None
        if layer != "obs_embedding":
            self._capture = FeatureCapture(select_blocks(actor_network.model.velocity.blocks, layer))

    @property
    def use_dispersive(self) -> bool:
        """Whether the dispersive term is computed now (``dispersive_coeff > 0``; read at every call, so a
        coefficient scheduled up from 0 switches it on)."""
        return bool(self.dispersive_coeff > 0)

    # -- schedule ----------------------------------------------------------------------------
    def step_schedule(self) -> float:
        """Advance ``n`` by one and set ``bc_coeff = lambda_BC(n)``; returns the new coefficient."""
        self.bc_schedule_step += 1
        value = self.bc_schedule(int(self.bc_schedule_step))
        self.bc_coeff.fill_(value)
        return value

    def train(self, mode: bool = True) -> DMPOLoss:
        super().train(mode)
        self.reference_network.eval()
        return self

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = list(super().out_keys) + ["loss_bc", "bc_coeff", "bc_mse", "loss_dispersive"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    # -- forward -----------------------------------------------------------------------------
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td_out = super().forward(tensordict)
        bc_loss, bc_mse, disp = self._regularisers(tensordict)
        td_out.set("loss_bc", bc_loss)
        td_out.set("bc_coeff", self.bc_coeff.detach().clone())
        td_out.set("bc_mse", bc_mse)
        # always present (0 while the coefficient is 0), so the output keys do not change with the schedule
        td_out.set("loss_dispersive", self.dispersive_coeff * disp if disp is not None else torch.zeros_like(bc_loss))
        return td_out

    def _regularisers(self, tensordict: TensorDictBase):
        actor: DMPOActor = self.actor_network
        batch = tensordict.batch_size
        need_bc = bool(self.bc_coeff > 0)
        use_disp = self.use_dispersive
        if not need_bc and not use_disp:
            zero = torch.zeros(batch, device=self.bc_coeff.device)
            return self._reduce_loss(zero, tensordict), zero.mean(), None
        ctx = (
            self.actor_network_params.to_module(actor, preserve_module_state=False)
            if self.functional
            else contextlib.nullcontext()
        )
        hooked = use_disp and self._capture is not None  # no feature capture for the BC term alone
        capture = self._capture.capture() if hooked else contextlib.nullcontext([])
        with ctx, capture as feats:
            a_theta, cond = actor.deterministic_chunk(tensordict)
        disp = None
        if use_disp:
            targets = [cond] if self._capture is None else list(feats)
            mask = self._valid_mask(tensordict)
            if mask is not None:
                flat = mask.reshape(-1)
                targets = [f[flat] for f in targets]
            disp = torch.stack([
                dispersive_loss(f, self.dispersive_variant, tau=self.dispersive_tau,
                                margin=self.dispersive_margin, normalize=True)
                for f in targets
            ]).mean()
        if need_bc:
            with torch.no_grad():
                a_ref, _ = actor.deterministic_chunk(tensordict, model=self.reference_network)
            sq = (a_theta - a_ref).pow(2).flatten(1).sum(-1).reshape(batch)
        else:
            sq = torch.zeros(batch, device=a_theta.device, dtype=a_theta.dtype)
        mask = self._valid_mask(tensordict)
        mse = sq.detach()[mask].mean() if mask is not None and mask.shape == sq.shape else sq.detach().mean()
        return self._reduce_loss(self.bc_coeff * sq, tensordict), mse, disp

    def total_loss(self, td_out: TensorDictBase) -> torch.Tensor:
        """Sum of the ``loss_*`` entries (scalar with ``reduction`` mean/sum)."""
        return sum(v for k, v in td_out.items() if k.startswith("loss_"))

