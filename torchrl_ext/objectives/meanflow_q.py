"""MeanFlow Q-learning: DMPO's off-policy actor-critic, as a TorchRL :class:`~torchrl.objectives.LossModule`.

The actor is the one-step MeanFlow policy of a ``dmpo`` checkpoint (a :class:`~torchrl_ext.actors.DMPOActor`):
``a_theta(s, e) = clamp(e - u_theta(e, t=1, r=0 | s))``, ``e ~ N(0, I)``, an action chunk of ``horizon``
rows of which the ``n_action_steps`` executed ones (the actor's ``window``) are what the critic sees.

* ``loss_actor = -Q(s, a_theta(s, e)) + alpha * L_MFI(s, a_data)``: the critics' mean value of the
  policy's action (critic parameters detached: gradients reach the actor only; the action clamp is
  straight-through, so an action past the range still gets the critic's gradient back into it;
  ``normalize_q_loss=True`` divides the Q term by its detached mean magnitude as TD3+BC does, off by
  default because it blows up when the values are near 0), plus ``alpha`` times the MeanFlow identity loss of
  the checkpoint's own BC objective (:meth:`DMPOModel.compute_loss`, dispersive term included) on the
  dataset's action chunk (``chunk`` key, ``(horizon, A)``).
* ``loss_qvalue``: each critic regresses the TD(0) target ``r + gamma (1 - terminated) V'(s')`` with
  ``V'(s') = max_k agg_j Qbar_j(s', a_theta(s', e_k))``: value-guided best-of-K over ``num_candidates``
  one-step samples, ``agg`` = ``min`` (default) or ``mean`` over the target critics ``Qbar`` (TorchRL's
  target parameters, updated by :class:`~torchrl.objectives.SoftUpdate` / ``HardUpdate``).
* ``loss_alpha = log_alpha * (mfi_target - L_MFI)`` (``L_MFI`` detached), minimised like SAC's
  temperature: the gradient step raises ``alpha`` while the policy's MeanFlow identity loss on the data
  is above ``mfi_target`` (the policy drifts from the data: hold it closer) and lowers it below (room to
  improve on the critic). This is dual ascent on the constraint ``E[L_MFI] <= mfi_target``, a trust
  region stated in the units of the method's own BC loss; ``mfi_target`` defaults to
  ``mfi_target_ratio`` (1.5) times ``L_MFI`` of the first batch the loss sees (the BC policy's own level).

Acting: :class:`BestOfKActor` draws ``num_candidates`` one-step chunks and executes the one the critics
value most (``num_candidates=1``: the plain one-step policy).

Keys (``set_keys`` renames every one): ``action`` (executed rows, normalised, as the TorchRL envs of
this package take them), ``chunk`` (dataset chunk for ``L_MFI``), ``value``, ``reward``, ``done``,
``terminated``, ``priority``, ``priority_weight``. Rewards of a chunk are summed by the env, so give
``gamma = gamma_per_step ** n_action_steps`` (the default of ``gamma=None``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor, nn
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _vmap_func, dispatch_value_estimator

from lerobot_dmpo.nn.critic import CriticNet, pick_best

from ..actors import DMPOActor

__all__ = ["BestOfKActor", "MeanFlowQLoss", "export_critics", "import_critics", "make_dmpo_qvalue"]


def make_dmpo_qvalue(actor: DMPOActor, *, hidden_sizes=(256, 256), layer_norm: bool = True,
                     action_key: NestedKey = "action", value_key: NestedKey = "state_action_value") -> TensorDictModule:
    """A critic ``Q(obs, executed action rows) -> value_key`` on ``actor``'s (normalised) state inputs: the
    :class:`~lerobot_dmpo.nn.critic.CriticNet` the ``dmpo`` checkpoint stores (see :func:`export_critics`)."""
    cfg = actor.config
    if cfg.image_features:
        raise ValueError(f"make_dmpo_qvalue takes state observations only; the policy sees {list(cfg.image_features)}")
    net = CriticNet(actor.policy.critic_in_dim, hidden_sizes, layer_norm)
    return TensorDictModule(net, in_keys=[*actor.observation_keys, action_key], out_keys=[value_key])


def _critic_state(params: TensorDictBase) -> dict[str, Tensor]:
    """One critic's parameters in the loss (keys ``module.mlp.*``) as a ``CriticNet`` state dict."""
    flat = params.flatten_keys(".")
    return {k.removeprefix("module."): v.detach().clone() for k, v in flat.items()}


def _same_critics(critic, loss: MeanFlowQLoss) -> bool:
    """Whether the policy's ensemble has the loss's critics' architecture and size."""
    net = loss.qvalue_network.module
    return (critic is not None and len(critic.nets) == loss.num_qvalue_nets
            and (critic.nets[0].hidden_dims, critic.nets[0].layer_norm) == (net.hidden_dims, net.layer_norm))


def export_critics(loss: MeanFlowQLoss, *, num_candidates: int | None = None) -> None:
    """Write the loss's trained critics into its actor's policy (``policy.critic``, saved with the LeRobot
    checkpoint) and set ``config.num_action_candidates`` (default: the loss's K), so that the saved policy
    acts best-of-K under ``lerobot-eval``."""
    policy = loss.actor_network.policy
    net = loss.qvalue_network.module
    critic = policy.critic
    if not _same_critics(critic, loss):
        critic = policy.attach_critics(loss.num_qvalue_nets, net.hidden_dims, net.layer_norm)
    for j, target in enumerate(critic.nets):
        target.load_state_dict(_critic_state(loss.qvalue_network_params[j]))
    policy.config.num_action_candidates = int(num_candidates or loss.num_candidates)


@torch.no_grad()
def import_critics(loss: MeanFlowQLoss) -> bool:
    """Start the loss's critics (and their targets) from the ones saved in its actor's policy, when the
    checkpoint has a matching ensemble; returns whether it did."""
    critic = loss.actor_network.policy.critic
    if not _same_critics(critic, loss):
        return False
    for j, source in enumerate(critic.nets):
        for name, value in source.state_dict().items():
            key = ("module", *name.split("."))
            loss.qvalue_network_params[j].get(key).data.copy_(value)
            loss.target_qvalue_network_params[j].get(key).data.copy_(value)
    return True


class MeanFlowQLoss(LossModule):
    """MeanFlow Q-learning loss (see the module docstring).

    Args:
        actor_network: a :class:`~torchrl_ext.actors.DMPOActor` (one-step MeanFlow; its ``num_steps`` is
            used for the candidates).
        qvalue_network: ``Q(obs, action) -> value`` (e.g. :func:`make_dmpo_qvalue`); duplicated into
            ``num_qvalue_nets`` independently re-initialised critics, with target copies.

    Keyword Args:
        num_qvalue_nets: critic ensemble size (2).
        num_candidates: K of the best-of-K target (5, as in the papers); 1 is the plain policy sample.
        alpha_init: initial ``alpha`` (1.0).
        mfi_target / mfi_target_ratio: the constraint level of ``loss_alpha`` (default: ratio x the first
            batch's ``L_MFI``).
        fixed_alpha: keep ``alpha`` at ``alpha_init`` (``loss_alpha`` is then 0 and has no gradient).
        q_aggregation: ``min`` (default) or ``mean`` over the target critics in the TD target.
        normalize_q_loss: divide the actor's Q term by its detached mean magnitude (False).
        bc_weight: weight ``beta`` of ``||a_theta(s, e) - a_ref(s, e)||^2`` (mean over the chunk, the same
            noise ``e``) to a frozen copy of the starting one-step policy ``a_ref`` (0: off, the method's plain
            ``-Q + alpha L_MFI``). The MeanFlow identity loss averages over many ``(t, r)`` intervals and
            barely constrains the one-jump map ``u(e, 1, 0)`` that acts, so on its own it lets ``-Q`` move
            the acting policy far off the data (see the README's Q-learning evidence).
        gamma: discount per macro step (default ``0.99 ** n_action_steps``).
        reduction: ``mean`` | ``sum`` | ``none``.
    """

    @dataclass
    class _AcceptedKeys:
        """TensorDict keys configurable through :meth:`set_keys`."""

        action: NestedKey = "action"
        chunk: NestedKey = "action_chunk"
        value: NestedKey = "state_action_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"

    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss_actor", "loss_qvalue", "loss_alpha"]
    actor_network: TensorDictModuleBase
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams  # set to None by convert_to_functional (no actor target)
    target_qvalue_network_params: TensorDictParams

    def __init__(self, actor_network: DMPOActor, qvalue_network: TensorDictModule, *, num_qvalue_nets: int = 2,
                 num_candidates: int = 5, alpha_init: float = 1.0, mfi_target: float | None = None,
                 mfi_target_ratio: float = 1.5, fixed_alpha: bool = False, q_aggregation: str = "min",
                 normalize_q_loss: bool = False, bc_weight: float = 0.0, gamma: float | None = None,
                 reduction: str = "mean"):
        super().__init__()
        if not isinstance(actor_network, DMPOActor):
            raise TypeError(f"actor_network must be a DMPOActor, got {type(actor_network).__name__}")
        if q_aggregation not in ("min", "mean"):
            raise ValueError(f"q_aggregation must be 'min' or 'mean', got {q_aggregation!r}")
        if num_candidates < 1 or num_qvalue_nets < 1:
            raise ValueError(f"num_candidates and num_qvalue_nets must be >= 1, got {num_candidates}, {num_qvalue_nets}")
        if bc_weight < 0:
            raise ValueError(f"bc_weight must be >= 0, got {bc_weight}")
        if alpha_init <= 0 or mfi_target_ratio <= 0:
            raise ValueError(f"alpha_init and mfi_target_ratio must be > 0, got {alpha_init}, {mfi_target_ratio}")
        self.bc_weight = float(bc_weight)
        # the frozen starting policy (before convert_to_functional: a copy of real weights)
        self.reference_network = copy.deepcopy(actor_network.model).requires_grad_(False).eval() if bc_weight else None
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(qvalue_network, "qvalue_network", num_qvalue_nets, create_target_params=True)
        self.num_qvalue_nets, self.num_candidates = num_qvalue_nets, num_candidates
        self.q_aggregation, self.normalize_q_loss, self.reduction = q_aggregation, normalize_q_loss, reduction
        self.fixed_alpha, self.mfi_target_ratio = fixed_alpha, mfi_target_ratio
        log_alpha = torch.tensor(math.log(alpha_init))
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.log_alpha = nn.Parameter(log_alpha)
        self.register_buffer("mfi_target", torch.tensor(float("nan") if mfi_target is None else float(mfi_target)))
        self.qvalue_vmap = _vmap_func(self.qvalue_network, in_dims=(None, 0), randomness="different")
        self.make_value_estimator(gamma=(0.99 ** actor_network.n_action_steps) if gamma is None else gamma)

    # -- TorchRL plumbing ------------------------------------------------------------------------
    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.detach().exp()

    @property
    def in_keys(self):
        keys = self.tensor_keys
        obs = list(self.actor_network.observation_keys)
        current = [*obs, keys.action, keys.chunk]
        following = [unravel_key(("next", k)) for k in (*obs, keys.reward, keys.done, keys.terminated)]
        return list(dict.fromkeys(current + following))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(value=self.tensor_keys.value, reward=self.tensor_keys.reward,
                                           done=self.tensor_keys.done, terminated=self.tensor_keys.terminated)


    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is not None:
            dispatch_value_estimator(self, value_type, supported=(ValueEstimators.TD0,), value_network=None, **hp)
        self._forward_value_estimator_keys()
        return self

    def reduce_loss(self, loss: Tensor, tensordict: TensorDictBase, *, reduction: str | None = None) -> Tensor:
        return self._reduce_loss(loss, tensordict, reduction=reduction or self.reduction,
                                 weights=self._maybe_get_priority_weight(tensordict))

    # -- pieces ----------------------------------------------------------------------------------
    def _chunks(self, obs_td: TensorDictBase, noise: Tensor, *, straight_through: bool = False,
                model: nn.Module | None = None) -> Tensor:
        """One-step (``num_steps``, noise-free MeanFlow jumps) chunks ``(N, horizon, A)`` from ``noise`` with
        the current actor parameters (or with ``model``, e.g. the frozen reference), clamped to the action
        range. ``straight_through``: the clamp passes gradients as the identity, so an action pushed past the
        range still gets the critic's gradient back into it (a plain clamp would zero it and leave the policy
        stuck at the boundary)."""
        actor = self.actor_network
        with self.actor_network_params.to_module(actor):
            obs, _ = actor.observations(obs_td)
            net = actor.model if model is None else model
            z = actor.chain().mean_path(net.u_fn(net.encode(obs)), noise)
        clamped = z.clamp(-actor.clip, actor.clip)
        return z + (clamped - z).detach() if straight_through else clamped

    def _q(self, obs_td: TensorDictBase, action: Tensor, params: TensorDictParams) -> Tensor:
        """All critics' values ``(num_qvalue_nets, *batch)`` of ``action`` (executed rows) at ``obs_td``."""
        td = obs_td.select(*self.actor_network.observation_keys).clone(False)
        td.set(self.tensor_keys.action, action)
        return self.qvalue_vmap(td, params).get(self.tensor_keys.value).squeeze(-1)

    def best_of_k(self, obs_td: TensorDictBase, *, target: bool = True, generator: torch.Generator | None = None,
                  aggregation: str | None = None, num_candidates: int | None = None,
                  return_chunk: bool = False):
        """Value-guided best-of-K at ``obs_td`` (batch ``[B]``): returns the chosen executed rows ``(B, n, A)``,
        its value ``(B,)`` and the candidates' values ``(K, B)`` (``agg`` over the critics: the target
        critics with ``target=True``, ``aggregation`` default ``q_aggregation``; ``K`` default
        ``num_candidates`` of the loss); with ``return_chunk`` also the chosen whole chunk ``(B, horizon, A)``."""
        actor, k = self.actor_network, num_candidates or self.num_candidates
        batch = obs_td.batch_size
        n = batch.numel()
        noise = torch.randn((k * n, actor.horizon, actor.action_dim), generator=generator)
        noise = noise.to(actor.model_device)
        rep = obs_td.select(*actor.observation_keys).reshape(-1).expand(k, n).reshape(k * n)
        chunks = self._chunks(rep, noise)
        rows = chunks[:, actor.window]
        params = self.target_qvalue_network_params if target else self.qvalue_network_params
        q = self._q(rep, rows, params).reshape(-1, k, n)
        agg = aggregation or self.q_aggregation
        q = q.min(0).values if agg == "min" else q.mean(0)
        value, chosen, chunk = pick_best(q, rows.reshape(k, n, *rows.shape[1:]), chunks.reshape(k, n, *chunks.shape[1:]))
        out = (chosen.reshape(*batch, *chosen.shape[1:]), value.reshape(batch), q.reshape(k, *batch))
        if return_chunk:
            out = (*out, chunk.reshape(*batch, *chunk.shape[1:]))
        return out

    def mfi_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Per-sample MeanFlow identity loss ``(B,)`` of the actor on the dataset chunk (``chunk`` key)."""
        actor = self.actor_network
        chunk = tensordict.get(self.tensor_keys.chunk, None)
        if chunk is None:
            raise KeyError(f"MeanFlowQLoss needs the dataset action chunk {self.tensor_keys.chunk!r} "
                           f"(horizon={actor.horizon} rows) for the MeanFlow identity loss")
        with self.actor_network_params.to_module(actor):
            obs, _ = actor.observations(tensordict)
            loss, info = actor.model.compute_loss({**obs, "action": chunk.reshape(-1, actor.horizon, actor.action_dim)})
        return loss, info

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        actor = self.actor_network
        n = tensordict.batch_size.numel()
        noise = torch.randn((n, actor.horizon, actor.action_dim), device=actor.model_device)
        flat = tensordict.reshape(-1)
        chunk = self._chunks(flat, noise, straight_through=True)
        rows = chunk[:, actor.window]
        q = self._q(flat, rows, self.qvalue_network_params.detach()).mean(0)  # critics frozen for the actor
        q_loss = -q
        if self.normalize_q_loss:
            q_loss = q_loss / q.detach().abs().mean().clamp_min(1e-6)
        mfi, _ = self.mfi_loss(flat)
        loss = q_loss + self.alpha * mfi
        info = {"q_policy": q.detach().mean(), "q_loss": q_loss.detach().mean()}
        if self.reference_network is not None:
            with torch.no_grad():
                z_ref = self._chunks(flat, noise, model=self.reference_network)
            dist = (chunk - z_ref).square().flatten(1).mean(-1)
            loss = loss + self.bc_weight * dist
            info["bc_mse"] = dist.detach().mean()
        loss = self.reduce_loss(loss.reshape(tensordict.batch_size), tensordict)
        return loss, mfi.detach(), info

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        keys = self.tensor_keys
        td = tensordict.reshape(-1).clone(False)
        with torch.no_grad():
            next_td = td.get("next")
            _, next_value, _ = self.best_of_k(next_td, target=True)
            td.set(("next", keys.value), next_value.unsqueeze(-1))
            target = self.value_estimator.value_estimate(td).squeeze(-1)
        pred = self._q(td, td.get(keys.action), self.qvalue_network_params)
        error = (pred - target).square()
        loss = self.reduce_loss(error.mean(0).reshape(tensordict.batch_size), tensordict)
        return loss, {"td_error": error.detach().max(0).values.reshape(tensordict.batch_size),
                      "target_value": target.detach().mean(), "q_data": pred.detach().mean()}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_actor, mfi, actor_info = self.actor_loss(tensordict)
        loss_qvalue, critic_info = self.qvalue_loss(tensordict)
        mfi_mean = mfi.mean()
        if torch.isnan(self.mfi_target):  # first batch: the BC policy's own level sets the constraint
            self.mfi_target.fill_(float(mfi_mean) * self.mfi_target_ratio)
        if self.fixed_alpha:
            loss_alpha = torch.zeros((), device=mfi.device)
        else:
            loss_alpha = self.log_alpha * (self.mfi_target - mfi_mean)
        tensordict.set(self.tensor_keys.priority, critic_info.pop("td_error"))
        result = TensorDict({
            "loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha,
            "alpha": self.alpha, "mfi_loss": mfi_mean, "mfi_target": self.mfi_target.clone(),
            **actor_info, **critic_info,
        })
        self._clear_weakrefs(tensordict, result, "actor_network_params", "qvalue_network_params",
                             "target_qvalue_network_params")
        return result


class BestOfKActor(TensorDictModuleBase):
    """Act with value-guided best-of-K: ``num_candidates`` one-step chunks, the one ``loss``'s critics value
    most (mean over the ensemble, as the saved LeRobot policy ranks them) is executed; writes the actor's
    ``action`` (executed rows) and the loss's ``chunk`` key (the chosen whole chunk, the MeanFlow identity
    loss's target when the transition is replayed)."""

    def __init__(self, loss: MeanFlowQLoss, *, num_candidates: int | None = None):
        super().__init__()
        self.__dict__["loss"] = loss
        self.num_candidates = num_candidates or loss.num_candidates
        self.in_keys = list(loss.actor_network.observation_keys)
        self.out_keys = [loss.tensor_keys.action, loss.tensor_keys.chunk]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss = self.__dict__["loss"]
        rows, _, _, chunk = loss.best_of_k(tensordict, target=False, aggregation="mean",
                                           num_candidates=self.num_candidates, return_chunk=True)
        tensordict.set(loss.tensor_keys.action, rows)
        tensordict.set(loss.tensor_keys.chunk, chunk)
        return tensordict
