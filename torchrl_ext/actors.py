"""TorchRL actors built from a ``dmpo`` LeRobot checkpoint: DMPO, DPPO and FPO.

All three are TensorDict modules around the checkpoint's :class:`~lerobot_dmpo.modeling_dmpo.DMPOModel`
that read the **normalised** LeRobot observation keys (``observation.state``,
``observation.environment_state``, ``observation.images.<cam>``; the env transform of
:mod:`torchrl_ext.envs` applies the checkpoint's preprocessor) and write ``"action"``: the executed
rows ``n_obs_steps - 1 ...`` of the chunk ``(*B, n_action_steps, A)``, normalised, unclamped (the env
transform clamps before unnormalising), exactly the rows ``DMPOPolicy.select_action`` executes.

**Chain actors** (:class:`DMPOActor`, :class:`DPPOActor`) walk the checkpoint's sampling chain
(:mod:`lerobot_dmpo.generative.chain`: MeanFlow jumps, Euler, DDIM or DDPM; ``K`` steps on the
chain's times) and make every transition Gaussian around the chain's mean,
``z_{k+1} ~ N(mean_k(z_k), sigma_k^2)``:

* DMPO: ``sigma_k = model.exploration_std(z_k, obs, t_k)``, learned, in ``[sigma_min, sigma_max]``;
  one step by default, ``a ~ N(e - u(e, 1, 0 | obs), sigma^2)``.
* DPPO: ``sigma_k = max(std_k, min_std)`` with ``std_k`` the generator's own noise (the DDPM
  posterior std; 0 for DDIM with ``eta = 0``): the denoising chain as an MDP, as in DPPO. Only the
  last ``ft_steps`` transitions are fine-tuned: the first ``K - ft_steps`` run the frozen
  pre-trained network (``frozen_model``) and are left out of the log-probability.

They write, besides ``"action"``, ``"dmpo_noise"`` (``e``, ``(*B, horizon, A)``), ``"dmpo_chain"``
(``K > 1``: ``z_1 .. z_{K-1}``, ``(*B, K - 1, horizon, A)``) and ``"action_log_prob"``, the sum of the
fine-tuned transitions' Gaussian log-densities (the last one over the executed rows only: the other rows
are never executed and carry no reward signal). :meth:`ChainActor.get_dist` rebuilds that
distribution *with gradients* from the stored noise and chain, so
:class:`~torchrl.objectives.ClipPPOLoss` computes ratios, entropy and ``kl_approx`` with its own machinery.

**FPO** (:class:`FPOActor`, a flow-matching checkpoint): the action is the flow sample from
``e ~ N(0, I)`` (no added noise, no density); the actor stores the full chunk ``x`` and ``N`` draws
``(tau_i, eps_i)`` with their conditional flow-matching losses ``L_old_i`` for the FPO ratio
``exp(L_old - L_new)`` (:class:`~torchrl_ext.objectives.FPOLoss`).

In deterministic exploration (``set_exploration_type(ExplorationType.DETERMINISTIC)``, also ``MODE`` /
``MEAN``) every actor uses ``e = 0`` and no noise. The networks always run in eval mode: PPO needs the
ratio of unchanged parameters to be exactly 1, which dropout or random-shift augmentation would break.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch import distributions as D

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.generative.chain import Chain
from lerobot_dmpo.modeling_dmpo import DMPOModel, DMPOPolicy

from .algos import algorithms_for, get_algorithm
from .checkpoint import load_dmpo_checkpoint

__all__ = [
    "ChainActor",
    "ChainDistribution",
    "DMPOActor",
    "DPPOActor",
    "FPOActor",
    "SampledNoisePolicy",
    "make_gaussian_actor",
]

NOISE_KEY = "dmpo_noise"
CHAIN_KEY = "dmpo_chain"
FPO_CHUNK_KEY = "fpo_chunk"
FPO_TAU_KEY = "fpo_tau"
FPO_EPS_KEY = "fpo_eps"
FPO_LOSS_KEY = "fpo_cfm_loss"
_DETERMINISTIC = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN, InteractionType.MEDIAN)



class ChainDistribution(D.Distribution):
    """Density of a stochastic K-step chain, conditioned on its stored intermediate states.

    ``log_prob(a) = sum_k log N(z_{k+1}; mu_k, sigma_k) + log N(a; mu_last, sigma_last)`` over the
    fine-tuned transitions, where the ``z`` are the states stored at collection time (with gradients
    through ``mu`` and ``sigma``). ``entropy()`` is the sum of the per-transition Gaussian entropies
    along the stored chain: by the chain rule, a one-sample estimate of the chain's entropy given ``e``.
    ``sample``/``rsample`` draw the last transition only (the earlier states are fixed by conditioning).
    """

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, final: D.Independent, prefix_log_prob: Tensor, prefix_entropy: Tensor):
        self.final = final
        self.prefix_log_prob = prefix_log_prob
        self.prefix_entropy = prefix_entropy
        super().__init__(final.batch_shape, final.event_shape, validate_args=False)

    def log_prob(self, value: Tensor) -> Tensor:
        return self.prefix_log_prob + self.final.log_prob(value)

    def entropy(self) -> Tensor:
        return self.prefix_entropy + self.final.entropy()

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        return self.final.rsample(sample_shape)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        with torch.no_grad():
            return self.rsample(sample_shape)

    @property
    def mean(self) -> Tensor:
        return self.final.mean

    @property
    def mode(self) -> Tensor:
        return self.final.mean

    @property
    def deterministic_sample(self) -> Tensor:
        return self.final.mean


class _PolicyActor(TensorDictModuleBase):
    """What every checkpoint actor shares: the policy, its processors, observation reading, env checks."""

    algo = ""

    def __init__(
        self,
        policy: DMPOPolicy,
        *,
        num_steps: int | None = None,
        init_from_ema: bool = True,
        preprocessor: Any = None,
        postprocessor: Any = None,
        observation_keys: Sequence[NestedKey] | None = None,
        action_key: NestedKey = "action",
    ):
        super().__init__()
        if not isinstance(policy, DMPOPolicy):
            raise TypeError(f"{type(self).__name__} needs a DMPOPolicy, got {type(policy).__name__}")
        cfg: DMPOConfig = policy.config
        allowed = get_algorithm(self.algo).generators
        if cfg.generator not in allowed:
            fits = algorithms_for(cfg.generator)
            raise ValueError(
                f"the checkpoint holds a generator={cfg.generator!r} policy but algo={self.algo!r} fine-tunes "
                f"{' or '.join(allowed)} policies; use algo={' or '.join(map(repr, fits))} for this checkpoint"
            )
        self.num_steps = int(num_steps or cfg.num_inference_steps)
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if init_from_ema and policy.ema_model is not None:
            policy.model.load_state_dict(policy.ema_model.state_dict())
        # The policy (with its EMA copy) is kept out of the module tree: only the networks the actor
        # uses are submodules, so loss modules see exactly the parameters that PPO updates.
        self.__dict__["_policy"] = policy
        self.model: DMPOModel = policy.model
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.config = cfg
        self.horizon, self.action_dim = cfg.horizon, policy.model.action_dim
        self.n_action_steps, self.n_obs_steps = cfg.n_action_steps, cfg.n_obs_steps
        self.window = slice(cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps)
        model_keys = list(policy.model.input_keys)
        self.observation_keys = list(observation_keys) if observation_keys is not None else model_keys
        if len(self.observation_keys) != len(model_keys):
            raise ValueError(
                f"observation_keys {self.observation_keys} must name the policy's {len(model_keys)} inputs {model_keys}"
            )
        self.model_keys = model_keys
        self.image_keys = set(cfg.image_features)
        self.action_key = action_key
        self.in_keys = list(self.observation_keys)

    @classmethod
    def from_pretrained(cls, pretrained: str | os.PathLike, *, device: str | torch.device = "cpu", **kwargs):
        """Actor from a ``dmpo`` checkpoint folder or Hub id, with its saved processors attached."""
        policy, pre, post = load_dmpo_checkpoint(pretrained, device=device)
        return cls(policy, preprocessor=pre, postprocessor=post, **kwargs)

    @property
    def policy(self) -> DMPOPolicy:
        """The wrapped LeRobot policy (its ``.model`` is the network this actor trains)."""
        return self.__dict__["_policy"]

    @property
    def clip(self) -> float:
        return self.config.clip_sample_range

    def train(self, mode: bool = True):
        super().train(mode)
        for m in self.children():
            m.eval()  # see the module docstring
        return self

    def prepare_for_saving(self) -> None:
        """Put the fine-tuned state into the policy before it is saved as a LeRobot checkpoint: the
        sampler steps become ``num_inference_steps`` and the trained weights the EMA copy LeRobot acts with."""
        self.policy.config.num_inference_steps = self.num_steps
        self.policy.sync_ema_from_model()

    # -- helpers -----------------------------------------------------------------------------
    def observations(self, td: TensorDictBase) -> tuple[dict[str, Tensor], torch.Size]:
        batch = td.batch_size
        obs = {}
        for td_key, model_key in zip(self.observation_keys, self.model_keys, strict=True):
            x = td.get(td_key, None)
            if x is None:
                raise KeyError(
                    f"{type(self).__name__} reads observation {td_key!r} but the tensordict has keys "
                    f"{sorted(map(str, td.keys(True, True)))}; build the env with torchrl_ext.envs.make_dmpo_env "
                    "(which maps env observations to LeRobot keys) or pass observation_keys="
                )
            x = x.reshape(-1, *x.shape[len(batch):])
            base = 3 if model_key in self.image_keys else 1
            if x.ndim == base + 1 and self.n_obs_steps > 1:
                raise ValueError(
                    f"{td_key!r} has no observation-history axis but the policy uses n_obs_steps="
                    f"{self.n_obs_steps}; stack frames in the env (make_dmpo_env does it with CatFrames)"
                )
            obs[model_key] = x
        return self.policy.prepare_observation(obs), batch

    def _chunk_shape(self) -> tuple[int, int]:
        return self.horizon, self.action_dim

    @staticmethod
    def _unflatten(x: Tensor, batch: torch.Size) -> Tensor:
        return x.reshape((*batch, *x.shape[1:]))

    def _noise(self, cond: Tensor, deterministic: bool) -> Tensor:
        shape = (cond.shape[0], *self._chunk_shape())
        return cond.new_zeros(shape) if deterministic else torch.randn(shape, device=cond.device, dtype=cond.dtype)

    @torch.no_grad()
    def sampled_noise_action(self, tensordict: TensorDictBase, generator: torch.Generator | None = None
                             ) -> TensorDictBase:
        """Write ``action`` as ``lerobot-eval`` acts with the saved checkpoint: ``e ~ N(0, I)`` (from
        ``generator``), the ``num_steps`` sampler (DDPM's own noise from ``generator`` too), the clamp,
        no exploration noise; the executed rows."""
        obs, batch = self.observations(tensordict)
        e = torch.randn((next(iter(obs.values())).shape[0], *self._chunk_shape()), generator=generator)
        chunk = self.model.generate_actions(obs, noise=e.to(self.model_device), num_steps=self.num_steps,
                                            generator=generator, **self._head())
        tensordict.set(self.action_key, self._unflatten(chunk[:, self.window], batch))
        return tensordict

    @property
    def model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _head(self) -> dict[str, Any]:
        """Keyword arguments of ``DMPOModel.generate_actions`` for the frozen first steps (none here)."""
        return {}

    def check_env(self, env) -> None:
        """Raise a clear error if ``env``'s observation keys / shapes or action shape do not fit.

        ``env`` is a TorchRL env whose policy-facing action is the executed chunk
        ``(n_action_steps, action_dim)`` (see :func:`torchrl_ext.envs.make_dmpo_env`).
        """
        obs_spec = env.observation_spec
        keys = list(obs_spec.keys(True, True))
        nb = env.batch_dims
        for td_key, model_key in zip(self.observation_keys, self.model_keys, strict=True):
            if td_key not in keys:
                raise KeyError(
                    f"the policy reads observation {td_key!r} but the env provides {sorted(map(str, keys))}; "
                    "check the checkpoint's input features against the task (state vs pixels obs_type) or "
                    "pass observation_keys="
                )
            shape = tuple(obs_spec[td_key].shape[nb:])
            if model_key in self.image_keys:
                expected = tuple(self.config.image_features[model_key].shape)
            else:
                expected = tuple(self.config.input_features[model_key].shape)
            if self.n_obs_steps > 1:
                expected = (self.n_obs_steps, *expected)
            if shape != expected:
                raise ValueError(
                    f"observation {td_key!r} has shape {shape} in the env but the policy was trained on "
                    f"{expected}; the checkpoint does not match this task"
                )
        act_spec = env.full_action_spec[self.action_key] if self.action_key in env.full_action_spec.keys(True, True) else None
        if act_spec is None:
            raise KeyError(f"the env has no action {self.action_key!r}; its actions are {env.full_action_spec.keys(True, True)}")
        ashape = tuple(act_spec.shape[nb:])
        if not ashape or ashape[-1] != self.action_dim:
            raise ValueError(
                f"action dimension mismatch: the policy outputs {self.action_dim}-dim actions but the env "
                f"expects shape {ashape}"
            )
        if len(ashape) != 2 or ashape[0] not in (self.n_action_steps, -1):
            raise ValueError(
                f"the env's action has shape {ashape}; {type(self).__name__} emits chunks ({self.n_action_steps}, "
                f"{self.action_dim}): wrap the env with torchrl's MultiAction (make_dmpo_env does it)"
            )


class ChainActor(_PolicyActor):
    """Stochastic chain actor for PPO (see the module docstring); :class:`DMPOActor` and
    :class:`DPPOActor` choose the exploration std.

    Args:
        policy: the :class:`DMPOPolicy` to fine-tune; the actor trains ``policy.model`` in place
            (``policy.ema_model`` is left alone until :meth:`prepare_for_saving`).

    Keyword Args:
        num_steps: chain steps ``K`` (default: the checkpoint's ``num_inference_steps``).
        ft_steps: the last ``ft_steps`` transitions are fine-tuned (default: all ``K``); the first
            ``K - ft_steps`` run a frozen copy of the pre-trained network, stored in the checkpoint
            (``frozen_model``, ``frozen_chain_steps``) so ``lerobot-eval`` samples the same chain.
        init_from_ema: copy the EMA weights (what ``lerobot-eval`` runs) into ``policy.model`` first.
        preprocessor / postprocessor: the checkpoint's LeRobot pipelines (set by ``from_pretrained``).
        observation_keys: observation keys to read (default: the policy's input keys).
        action_key / log_prob_key / noise_key / chain_key: output keys (nested keys allowed).
    """

    def __init__(
        self,
        policy: DMPOPolicy,
        *,
        num_steps: int | None = None,
        ft_steps: int | None = None,
        init_from_ema: bool = True,
        preprocessor: Any = None,
        postprocessor: Any = None,
        observation_keys: Sequence[NestedKey] | None = None,
        action_key: NestedKey = "action",
        log_prob_key: NestedKey = "action_log_prob",
        noise_key: NestedKey = NOISE_KEY,
        chain_key: NestedKey = CHAIN_KEY,
    ):
        super().__init__(policy, num_steps=num_steps, init_from_ema=init_from_ema, preprocessor=preprocessor,
                         postprocessor=postprocessor, observation_keys=observation_keys, action_key=action_key)
        ft = self.num_steps if ft_steps is None else int(ft_steps)
        if not 1 <= ft <= self.num_steps:
            raise ValueError(f"ft_steps must be in [1, num_steps={self.num_steps}], got {ft_steps}")
        self.first_ft = self.num_steps - ft
        self.frozen_model = policy.freeze_chain_head(self.first_ft) if self.first_ft else None
        self.log_prob_key, self.noise_key, self.chain_key = log_prob_key, noise_key, chain_key
        self.out_keys = [action_key, noise_key, log_prob_key] + ([chain_key] if self.num_steps > 1 else [])
        self.train()

    # TorchRL's PPO losses read these to set their action / log-prob keys.
    @property
    def log_prob_keys(self) -> list[NestedKey]:
        return [self.log_prob_key]

    @property
    def dist_sample_keys(self) -> list[NestedKey]:
        return [self.action_key]

    def set_keys(self, **keys: NestedKey) -> None:
        """Rename output keys (``action``, ``log_prob``, ``noise``, ``chain``); the losses call it."""
        for name, value in keys.items():
            setattr(self, f"{name}_key", value)
        self.out_keys = ([self.action_key, self.noise_key, self.log_prob_key]
                         + ([self.chain_key] if self.num_steps > 1 else []))

    def chain(self) -> Chain:
        return self.model.chain(self.num_steps)

    def _head(self) -> dict[str, Any]:
        return {"frozen": self.frozen_model, "frozen_steps": self.first_ft} if self.first_ft else {}

    def prepare_for_saving(self) -> None:
        super().prepare_for_saving()
        self.policy.config.frozen_chain_steps = self.first_ft

    def sigma(self, z: Tensor, cond: Tensor, t: Tensor, gen_std: float, net: DMPOModel) -> Tensor:
        """Exploration std of the transition that starts from state ``z`` at chain time ``t`` (full chunk
        shape); ``gen_std`` is the generator's own std of that transition."""
        raise NotImplementedError

    def _transition(self, chain: Chain, z: Tensor, k: int, cond: Tensor, net: DMPOModel) -> tuple[Tensor, Tensor]:
        """Mean and std of transition ``k`` (the last one restricted to the executed rows)."""
        mu, gen_std = chain.step(net.u_fn(cond), z, k)
        sigma = self.sigma(z, cond, chain.times[k], gen_std, net)
        if k == self.num_steps - 1:
            mu, sigma = mu[:, self.window], sigma[:, self.window]
        return mu, sigma

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, batch = self.observations(tensordict)
        cond = self.model.encode(obs)
        cond_frozen = self.frozen_model.encode(obs) if self.first_ft else None
        deterministic = interaction_type() in _DETERMINISTIC
        e = self._noise(cond, deterministic)
        chain = self.chain()
        z, states, log_prob = e, [], cond.new_zeros(cond.shape[0])
        for k in range(self.num_steps):
            frozen = k < self.first_ft
            net, c = (self.frozen_model, cond_frozen) if frozen else (self.model, cond)
            mu, sigma = self._transition(chain, z, k, c, net)
            last = k == self.num_steps - 1
            if deterministic:
                x = mu.clamp(-self.clip, self.clip) if last else mu
            else:
                x = mu + sigma * torch.randn_like(mu)
            if not frozen:  # same arithmetic as get_dist, so unchanged parameters give a ratio of exactly 1
                log_prob = log_prob + D.Independent(D.Normal(mu, sigma), 2).log_prob(x)
            if not last:
                states.append(x)
            z = x
        tensordict.set(self.action_key, self._unflatten(z, batch))
        tensordict.set(self.noise_key, self._unflatten(e, batch))
        tensordict.set(self.log_prob_key, self._unflatten(log_prob, batch))
        if self.num_steps > 1:
            tensordict.set(self.chain_key, self._unflatten(torch.stack(states, 1), batch))
        return tensordict

    def get_dist(self, tensordict: TensorDictBase) -> D.Distribution:
        """Distribution of the stored action given the stored noise and chain, with gradients into the
        fine-tuned transitions only."""
        obs, batch = self.observations(tensordict)
        e = tensordict.get(self.noise_key, None)
        if e is None:
            raise KeyError(
                f"get_dist needs the initial noise {self.noise_key!r} that {type(self).__name__} stored at "
                "collection time; collect the data with this actor"
            )
        states = [e.reshape(-1, *self._chunk_shape())]
        if self.num_steps > 1:
            stored = tensordict.get(self.chain_key, None)
            if stored is None:
                raise KeyError(f"num_steps={self.num_steps} needs the stored chain {self.chain_key!r}")
            states += list(stored.reshape(-1, self.num_steps - 1, *self._chunk_shape()).unbind(1))
        cond = self.model.encode(obs)
        chain = self.chain()
        prefix_lp = cond.new_zeros(cond.shape[0])
        prefix_ent = cond.new_zeros(cond.shape[0])
        for k in range(self.first_ft, self.num_steps - 1):
            mu, sigma = self._transition(chain, states[k], k, cond, self.model)
            step = D.Independent(D.Normal(mu, sigma), 2)
            prefix_lp = prefix_lp + step.log_prob(states[k + 1])
            prefix_ent = prefix_ent + step.entropy()
        mu, sigma = self._transition(chain, states[-1], self.num_steps - 1, cond, self.model)
        final = D.Independent(D.Normal(self._unflatten(mu, batch), self._unflatten(sigma, batch)), 2)
        if self.first_ft == self.num_steps - 1:
            return final
        return ChainDistribution(final, self._unflatten(prefix_lp, batch), self._unflatten(prefix_ent, batch))

    def deterministic_chunk(self, tensordict: TensorDictBase, model: nn.Module | None = None,
                            clamp: bool = False) -> tuple[Tensor, Tensor]:
        """Noise-free chunk ``a(obs, e=0)`` ``(N, horizon, A)`` with gradients, and the embedding.

        ``model`` defaults to this actor's network; the BC regulariser passes the frozen reference.
        Unclamped by default (the regulariser wants gradients everywhere).
        """
        obs, _ = self.observations(tensordict)
        net = self.model if model is None else model
        cond = net.encode(obs)
        head = None
        if self.first_ft:
            with torch.no_grad():
                head = self.frozen_model.u_fn(self.frozen_model.encode(obs))
        z = self.chain().mean_path(net.u_fn(cond), cond.new_zeros(cond.shape[0], *self._chunk_shape()),
                                   head_u_fn=head, head_steps=self.first_ft)
        if clamp:
            z = z.clamp(-self.clip, self.clip)
        return z, cond


class DMPOActor(ChainActor):
    """DMPO's actor: the MeanFlow chain (one step by default) with a learned, bounded exploration std
    ``model.exploration_std`` (see the module docstring). ``exploration_sigma=(min, max)`` changes the
    bounds (config and network, so the saved checkpoint records them)."""

    algo = "dmpo"

    def __init__(self, policy: DMPOPolicy, *, exploration_sigma: tuple[float, float] | None = None, **kwargs):
        super().__init__(policy, **kwargs)
        if exploration_sigma is not None:
            self.set_exploration_bounds(*exploration_sigma)

    def set_exploration_bounds(self, sigma_min: float, sigma_max: float) -> None:
        """Change ``[sigma_min, sigma_max]``; the std keeps its relative position inside the range."""
        self.model.exploration_std.set_bounds(sigma_min, sigma_max)
        for cfg in {id(self.config): self.config, id(self.policy.config): self.policy.config}.values():
            cfg.exploration_sigma_min, cfg.exploration_sigma_max = float(sigma_min), float(sigma_max)
        if self.policy.ema_model is not None:
            self.policy.ema_model.exploration_std.set_bounds(sigma_min, sigma_max)

    def sigma(self, z, cond, t, gen_std, net):
        return net.exploration_std(z, cond, t.to(device=z.device, dtype=z.dtype).expand(z.shape[0]))


class DPPOActor(ChainActor):
    """DPPO's actor: the denoising chain as an MDP, ``sigma_k = max(std_k, min_std)`` (fixed, the
    generator's own noise bounded below), the last ``ft_steps`` transitions fine-tuned."""

    algo = "dppo"

    def __init__(self, policy: DMPOPolicy, *, min_std: float = 0.1, **kwargs):
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0 (it keeps every transition's density finite), got {min_std}")
        self.min_std = float(min_std)
        super().__init__(policy, **kwargs)

    def sigma(self, z, cond, t, gen_std, net):
        return torch.full_like(z, max(gen_std, self.min_std))


class FPOActor(_PolicyActor):
    """FPO's actor for a ``flow_matching`` checkpoint: the Euler-sampled chunk from ``e ~ N(0, I)`` and,
    for the ratio, ``num_draws`` draws ``(tau, eps)`` with their conditional flow-matching losses
    ``L_old`` (the mean over the chunk's elements of ``||u(z_tau, tau, tau) - (eps - x)||^2``,
    ``z_tau = (1 - tau) x + tau eps``).

    Writes ``action`` (executed rows), ``fpo_chunk`` ``(*B, horizon, A)`` (the clamped sample ``x``),
    ``fpo_tau`` ``(*B, N)``, ``fpo_eps`` ``(*B, N, horizon, A)`` and ``fpo_cfm_loss`` ``(*B, N)``.
    """

    algo = "fpo"

    def __init__(self, policy: DMPOPolicy, *, num_draws: int = 8, chunk_key: NestedKey = FPO_CHUNK_KEY,
                 tau_key: NestedKey = FPO_TAU_KEY, eps_key: NestedKey = FPO_EPS_KEY,
                 cfm_loss_key: NestedKey = FPO_LOSS_KEY, **kwargs):
        super().__init__(policy, **kwargs)
        if num_draws < 1:
            raise ValueError(f"num_draws must be >= 1, got {num_draws}")
        self.num_draws = int(num_draws)
        self.chunk_key, self.tau_key, self.eps_key, self.cfm_loss_key = chunk_key, tau_key, eps_key, cfm_loss_key
        self.out_keys = [self.action_key, chunk_key, tau_key, eps_key, cfm_loss_key]
        self.train()

    def set_keys(self, **keys: NestedKey) -> None:
        for name, value in keys.items():
            setattr(self, f"{name}_key", value)
        self.out_keys = [self.action_key, self.chunk_key, self.tau_key, self.eps_key, self.cfm_loss_key]

    def cfm_losses(self, obs: dict[str, Tensor], chunk: Tensor, tau: Tensor, eps: Tensor) -> Tensor:
        """``(N_batch, num_draws)`` conditional flow-matching losses of ``chunk`` (with gradients)."""
        n, d = tau.shape
        cond = self.model.encode(obs)
        x = chunk.unsqueeze(1).expand(n, d, *chunk.shape[1:]).reshape(n * d, *chunk.shape[1:])
        t = tau.reshape(n * d)
        e = eps.reshape(n * d, *chunk.shape[1:])
        z = (1 - t)[:, None, None] * x + t[:, None, None] * e
        u = self.model.u(z, t, t, cond.repeat_interleave(d, dim=0))
        return (u - (e - x)).pow(2).flatten(1).mean(dim=1).reshape(n, d)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, batch = self.observations(tensordict)
        cond = self.model.encode(obs)
        deterministic = interaction_type() in _DETERMINISTIC
        chunk = self.model.chain(self.num_steps).sample(self.model.u_fn(cond), self._noise(cond, deterministic))
        n = chunk.shape[0]
        tau = torch.rand(n, self.num_draws, device=chunk.device, dtype=chunk.dtype)
        eps = torch.randn(n, self.num_draws, *chunk.shape[1:], device=chunk.device, dtype=chunk.dtype)
        loss_old = self.cfm_losses(obs, chunk, tau, eps)
        for key, value in ((self.action_key, chunk[:, self.window]), (self.chunk_key, chunk), (self.tau_key, tau),
                           (self.eps_key, eps), (self.cfm_loss_key, loss_old)):
            tensordict.set(key, self._unflatten(value, batch))
        return tensordict


class SampledNoisePolicy(TensorDictModuleBase):
    """An actor's policy as ``lerobot-eval`` runs the saved checkpoint (``e ~ N(0, I)`` from ``generator``,
    no exploration noise), as a TensorDict module for ``env.rollout``; see
    :meth:`ChainActor.sampled_noise_action`."""

    def __init__(self, actor: _PolicyActor, generator: torch.Generator | None = None):
        super().__init__()
        self.__dict__["_actor"] = actor  # not a submodule: this wrapper owns no parameters
        self.generator = generator
        self.in_keys, self.out_keys = list(actor.in_keys), [actor.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.__dict__["_actor"].sampled_noise_action(tensordict, generator=self.generator)


def make_gaussian_actor(obs_key: NestedKey, obs_dim: int, action_spec, *, hidden_sizes: Sequence[int] = (256, 256)):
    """TorchRL's stock Gaussian policy (``ProbabilisticActor`` + ``TanhNormal`` on an MLP), the from-scratch
    PPO baseline; actions in ``[-1, 1]``."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.envs.utils import ExplorationType
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    act_dim = action_spec.shape[-1]
    net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(hidden_sizes),
                            activation_class=nn.Tanh), NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[obs_key], out_keys=["loc", "scale"]),
        spec=action_spec, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )

