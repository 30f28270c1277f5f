"""TorchRL actor and critic built from a ``dmpo`` LeRobot checkpoint.

:class:`DMPOActor` is a TensorDict module around the checkpoint's :class:`DMPOModel` that

* reads the **normalised** LeRobot observation keys (``observation.state``,
  ``observation.environment_state``, ``observation.images.<cam>``; the env transform of
  :mod:`torchrl_ext.envs` applies the checkpoint's preprocessor),
* samples the action chunk with the MeanFlow sampler plus a learned, bounded Gaussian exploration
  noise, and writes

  ========================== ===============================================================
  ``"action"``               the executed actions ``(*B, n_action_steps, A)``, normalised units,
                             *unclamped* (the env transform clamps to the action range before
                             unnormalising); rows ``n_obs_steps - 1 ...`` of the chunk, exactly
                             the rows ``DMPOPolicy.select_action`` executes.
  ``"dmpo_noise"``           the initial noise ``e`` ``(*B, horizon, A)``.
  ``"dmpo_chain"``           (``K > 1`` only) the sampled intermediate chain states
                             ``z_1 .. z_{K-1}``: ``(*B, K - 1, horizon, A)``.
  ``"action_log_prob"``      ``log pi(action, chain | obs, e)`` ``(*B,)``.
  ========================== ===============================================================

Exploration (one step, the default): ``a ~ N(e - u(e, 1, 0 | obs), sigma^2)`` with
``sigma = model.exploration_std(e, cond, t=1)`` in ``[sigma_min, sigma_max]``. With ``K`` steps on
``t_k = 1 - k / K`` every jump ``z_{k+1} ~ N(z_k - (t_k - t_{k+1}) u(z_k, t_k, t_{k+1}), sigma_k^2)``
adds such noise and the log-probability is the sum over the chain (DPPO-style). The intermediate
states are full chunks; the last jump only matters on the executed rows, so its density is taken
over those rows (the other rows of the chunk are never executed and carry no reward signal).

:meth:`DMPOActor.get_dist` rebuilds that distribution *with gradients* from the stored noise and
chain, so :class:`~torchrl.objectives.ClipPPOLoss` computes ratios, entropy and ``kl_approx`` with
its own machinery. ``K = 1``: an ``Independent(Normal)`` over ``(n_action_steps, A)``; ``K > 1``:
:class:`MeanFlowChainDistribution`.

In deterministic exploration (``set_exploration_type(ExplorationType.DETERMINISTIC)``, also
``MODE`` / ``MEAN``) the actor uses ``e = 0`` and no noise: the action is the clamped noise-free
chunk ``DMPOPolicy.predict_action_chunk(obs, noise=0)`` would give (one network evaluation for
``K = 1``).

The network always runs in eval mode: PPO needs the ratio of unchanged parameters to be exactly 1,
which dropout or random-shift augmentation would break.
"""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch import distributions as D
from torchrl.modules import MLP, ValueOperator

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.generative.meanflow import time_grid
from lerobot_dmpo.modeling_dmpo import DMPOPolicy

__all__ = [
    "DMPOActor",
    "DMPOValueNetwork",
    "MeanFlowChainDistribution",
    "SampledNoisePolicy",
    "load_dmpo_checkpoint",
    "make_dmpo_critic",
]

NOISE_KEY = "dmpo_noise"
CHAIN_KEY = "dmpo_chain"
_DETERMINISTIC = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN, InteractionType.MEDIAN)


# ----------------------------------------------------------------------------- checkpoint loading
def _read_config_json(pretrained: str | os.PathLike) -> dict[str, Any]:
    path = Path(pretrained)
    if path.is_dir():
        cfg_file = path / "config.json"
        if not cfg_file.is_file():
            raise FileNotFoundError(
                f"{path} has no config.json: pass a LeRobot `pretrained_model/` folder "
                "(e.g. OUTPUT_DIR/checkpoints/last/pretrained_model) or a Hub repo id"
            )
    elif path.exists():
        raise ValueError(f"{path} is a file; pass the checkpoint folder that contains config.json")
    else:
        from huggingface_hub import hf_hub_download

        try:
            cfg_file = Path(hf_hub_download(str(pretrained), "config.json"))
        except Exception as err:  # offline, missing repo, ...
            raise FileNotFoundError(
                f"{pretrained!r} is neither a local checkpoint folder nor a reachable Hub repo id ({err})"
            ) from err
    with open(cfg_file) as f:
        return json.load(f)


def load_dmpo_checkpoint(
    pretrained: str | os.PathLike, *, device: str | torch.device = "cpu"
) -> tuple[DMPOPolicy, Any, Any]:
    """Load ``(policy, preprocessor, postprocessor)`` from a ``dmpo`` checkpoint folder or Hub id.

    The processors are the ones saved with the checkpoint (``policy_preprocessor.json`` /
    ``policy_postprocessor.json``), loaded with LeRobot's ``make_pre_post_processors`` with the
    device step pointed at ``device``, as ``lerobot-eval`` does.

    Raises:
        ValueError: the checkpoint is not a ``dmpo`` policy.
        FileNotFoundError: no checkpoint at that path / id.
    """
    raw = _read_config_json(pretrained)
    ptype = raw.get("type")
    if ptype != "dmpo":
        raise ValueError(
            f"{pretrained} is a {ptype!r} policy checkpoint, not a 'dmpo' one; DMPO fine-tuning needs a "
            "checkpoint trained with `lerobot-train --policy.type=dmpo`"
        )
    from lerobot.policies.factory import make_pre_post_processors

    policy = DMPOPolicy.from_pretrained(str(pretrained))
    policy.to(device)
    overrides = {"device_processor": {"device": str(device)}}
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(pretrained), preprocessor_overrides=overrides
    )
    return policy, pre, post


# ----------------------------------------------------------------------------- distributions
class MeanFlowChainDistribution(D.Distribution):
    """Density of a K-step stochastic MeanFlow chain, conditioned on its stored intermediate states.

    ``log_prob(a) = sum_{k < K-1} log N(z_{k+1}; mu_k, sigma_k) + log N(a; mu_{K-1}, sigma_{K-1})``
    where the ``z`` are the states stored at collection time (with gradients through ``mu`` and
    ``sigma``). ``entropy()`` is the sum of the per-jump Gaussian entropies along the stored chain:
    by the chain rule, a one-sample estimate of the entropy of the whole chain given ``e``.
    ``sample``/``rsample`` draw the last jump only (the earlier states are fixed by conditioning).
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


# ----------------------------------------------------------------------------- actor
class DMPOActor(TensorDictModuleBase):
    """Stochastic MeanFlow actor for PPO fine-tuning of a ``dmpo`` checkpoint.

    Args:
        policy: the :class:`DMPOPolicy` to fine-tune. The actor trains ``policy.model`` in place
            (``policy.ema_model``, if any, is left alone: call ``policy.sync_ema_from_model()``
            before saving, as :func:`torchrl_ext.finetune.save_lerobot_checkpoint` does).

    Keyword Args:
        num_steps: sampler steps ``K`` (default: ``config.num_inference_steps``, 1 for DMPO).
            :func:`torchrl_ext.finetune.save_lerobot_checkpoint` records it in the saved config.
        init_from_ema: copy the EMA weights (what ``lerobot-eval`` runs) into ``policy.model``
            before fine-tuning, so RL starts from the evaluated policy. Default ``True``.
        preprocessor / postprocessor: the checkpoint's LeRobot pipelines, kept for the env
            transform and for saving (set by :meth:`from_pretrained`).
        observation_keys: observation keys to read (default: the policy's input keys).
        action_key / log_prob_key / noise_key / chain_key: output keys (nested keys allowed).

    Shapes: see the module docstring. Any number of leading batch dims is accepted.
    """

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
        log_prob_key: NestedKey = "action_log_prob",
        noise_key: NestedKey = NOISE_KEY,
        chain_key: NestedKey = CHAIN_KEY,
        exploration_sigma: tuple[float, float] | None = None,
    ):
        super().__init__()
        if not isinstance(policy, DMPOPolicy):
            raise TypeError(f"DMPOActor needs a DMPOPolicy, got {type(policy).__name__}")
        cfg: DMPOConfig = policy.config
        self.num_steps = int(num_steps or cfg.num_inference_steps)
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if init_from_ema and policy.ema_model is not None:
            policy.model.load_state_dict(policy.ema_model.state_dict())
        # The policy (with its EMA copy) is kept out of the module tree: only the trained network
        # is a submodule, so loss modules see exactly the parameters that PPO updates.
        self.__dict__["_policy"] = policy
        self.model = policy.model
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.config = cfg
        self.horizon = cfg.horizon
        self.action_dim = policy.model.action_dim
        self.n_action_steps = cfg.n_action_steps
        self.n_obs_steps = cfg.n_obs_steps
        self.window = slice(cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps)
        self.clip = cfg.clip_sample_range
        model_keys = list(policy.model.input_keys)
        self.observation_keys = list(observation_keys) if observation_keys is not None else model_keys
        if len(self.observation_keys) != len(model_keys):
            raise ValueError(
                f"observation_keys {self.observation_keys} must name the policy's {len(model_keys)} inputs {model_keys}"
            )
        self._model_keys = model_keys
        self._image_keys = set(cfg.image_features)
        self.action_key, self.log_prob_key = action_key, log_prob_key
        self.noise_key, self.chain_key = noise_key, chain_key
        self.in_keys = list(self.observation_keys)
        self.out_keys = [action_key, noise_key, log_prob_key] + ([chain_key] if self.num_steps > 1 else [])
        if exploration_sigma is not None:
            self.set_exploration_bounds(*exploration_sigma)
        self.model.eval()

    def set_exploration_bounds(self, sigma_min: float, sigma_max: float) -> None:
        """Change ``[sigma_min, sigma_max]`` of the exploration std (config and network, so the saved
        checkpoint records it). The std keeps its relative position inside the range."""
        self.model.exploration_std.set_bounds(sigma_min, sigma_max)
        for cfg in {id(self.config): self.config, id(self.policy.config): self.policy.config}.values():
            cfg.exploration_sigma_min, cfg.exploration_sigma_max = float(sigma_min), float(sigma_max)
        if self.policy.ema_model is not None:
            self.policy.ema_model.exploration_std.set_bounds(sigma_min, sigma_max)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls, pretrained: str | os.PathLike, *, device: str | torch.device = "cpu", **kwargs
    ) -> DMPOActor:
        """Actor from a ``dmpo`` checkpoint folder or Hub id, with its saved processors attached."""
        policy, pre, post = load_dmpo_checkpoint(pretrained, device=device)
        return cls(policy, preprocessor=pre, postprocessor=post, **kwargs)

    @property
    def policy(self) -> DMPOPolicy:
        """The wrapped LeRobot policy (its ``.model`` is the network this actor trains)."""
        return self.__dict__["_policy"]

    # TorchRL's PPO losses read these to set their action / log-prob keys.
    @property
    def log_prob_keys(self) -> list[NestedKey]:
        return [self.log_prob_key]

    @property
    def dist_sample_keys(self) -> list[NestedKey]:
        return [self.action_key]

    def train(self, mode: bool = True) -> DMPOActor:
        super().train(mode)
        self.model.eval()  # see the module docstring
        return self

    # -- maths -------------------------------------------------------------------------------
    def _observations(self, td: TensorDictBase) -> tuple[dict[str, Tensor], torch.Size]:
        batch = td.batch_size
        obs = {}
        for td_key, model_key in zip(self.observation_keys, self._model_keys, strict=True):
            x = td.get(td_key, None)
            if x is None:
                raise KeyError(
                    f"DMPOActor reads observation {td_key!r} but the tensordict has keys "
                    f"{sorted(map(str, td.keys(True, True)))}; build the env with torchrl_ext.envs.make_dmpo_env "
                    "(which maps env observations to LeRobot keys) or pass observation_keys="
                )
            x = x.reshape(-1, *x.shape[len(batch):])
            base = 3 if model_key in self._image_keys else 1
            if x.ndim == base + 1 and self.n_obs_steps > 1:
                raise ValueError(
                    f"{td_key!r} has no observation-history axis but the policy uses n_obs_steps="
                    f"{self.n_obs_steps}; stack frames in the env (make_dmpo_env does it with CatFrames)"
                )
            obs[model_key] = x
        return self.policy.prepare_observation(obs), batch

    def _step_mean(self, z: Tensor, t: Tensor, r: Tensor, cond: Tensor) -> Tensor:
        """Mean of one jump ``z - (t - r) u(z, t, r)`` (Euler ``u(z, t, t)`` for flow matching)."""
        return self.model.step_mean(z, t, r, cond)

    def _sigma(self, z: Tensor, cond: Tensor, t: Tensor) -> Tensor:
        return self.model.exploration_std(z, cond, t.expand(z.shape[0]))

    def _chunk_shape(self) -> tuple[int, int]:
        return self.horizon, self.action_dim

    @staticmethod
    def _unflatten(x: Tensor, batch: torch.Size) -> Tensor:
        return x.reshape((*batch, *x.shape[1:]))

    def _jump(self, z: Tensor, k: int, grid: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and std of jump ``k`` from state ``z`` (the last jump restricted to the executed rows)."""
        mu = self._step_mean(z, grid[k], grid[k + 1], cond)
        sigma = self._sigma(z, cond, grid[k])
        if k == self.num_steps - 1:
            mu, sigma = mu[:, self.window], sigma[:, self.window]
        return mu, sigma

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, batch = self._observations(tensordict)
        cond = self.model.encode(obs)
        n = cond.shape[0]
        deterministic = interaction_type() in _DETERMINISTIC
        shape = (n, *self._chunk_shape())
        e = cond.new_zeros(shape) if deterministic else torch.randn(shape, device=cond.device, dtype=cond.dtype)
        grid = time_grid(self.num_steps, device=cond.device, dtype=cond.dtype)
        z, chain, log_prob = e, [], cond.new_zeros(n)
        for k in range(self.num_steps):
            mu, sigma = self._jump(z, k, grid, cond)
            last = k == self.num_steps - 1
            if deterministic:
                x = mu.clamp(-self.clip, self.clip) if last else mu
            else:
                x = mu + sigma * torch.randn_like(mu)
            # Same arithmetic as get_dist, so unchanged parameters give a ratio of exactly 1.
            log_prob = log_prob + D.Independent(D.Normal(mu, sigma), 2).log_prob(x)
            if not last:
                chain.append(x)
            z = x
        tensordict.set(self.action_key, self._unflatten(z, batch))
        tensordict.set(self.noise_key, self._unflatten(e, batch))
        tensordict.set(self.log_prob_key, self._unflatten(log_prob, batch))
        if self.num_steps > 1:
            tensordict.set(self.chain_key, self._unflatten(torch.stack(chain, 1), batch))
        return tensordict

    def get_dist(self, tensordict: TensorDictBase) -> D.Distribution:
        """Distribution of the stored action given the stored noise (and chain), with gradients."""
        obs, batch = self._observations(tensordict)
        e = tensordict.get(self.noise_key, None)
        if e is None:
            raise KeyError(
                f"get_dist needs the initial noise {self.noise_key!r} that DMPOActor stored at collection time; "
                "collect the data with this actor"
            )
        states = [e.reshape(-1, *self._chunk_shape())]
        if self.num_steps > 1:
            chain = tensordict.get(self.chain_key, None)
            if chain is None:
                raise KeyError(f"num_steps={self.num_steps} needs the stored chain {self.chain_key!r}")
            states += list(chain.reshape(-1, self.num_steps - 1, *self._chunk_shape()).unbind(1))
        cond = self.model.encode(obs)
        grid = time_grid(self.num_steps, device=cond.device, dtype=cond.dtype)
        prefix_lp = cond.new_zeros(cond.shape[0])
        prefix_ent = cond.new_zeros(cond.shape[0])
        for k in range(self.num_steps - 1):
            mu, sigma = self._jump(states[k], k, grid, cond)
            step = D.Independent(D.Normal(mu, sigma), 2)
            prefix_lp = prefix_lp + step.log_prob(states[k + 1])
            prefix_ent = prefix_ent + step.entropy()
        mu, sigma = self._jump(states[-1], self.num_steps - 1, grid, cond)
        final = D.Independent(D.Normal(self._unflatten(mu, batch), self._unflatten(sigma, batch)), 2)
        if self.num_steps == 1:
            return final
        return MeanFlowChainDistribution(final, self._unflatten(prefix_lp, batch), self._unflatten(prefix_ent, batch))

    @torch.no_grad()
    def sampled_noise_action(self, tensordict: TensorDictBase, generator: torch.Generator | None = None
                             ) -> TensorDictBase:
        """Write ``action`` as ``lerobot-eval`` acts with the saved checkpoint: ``e ~ N(0, I)`` (from
        ``generator``), the ``num_steps`` sampler, the clamp, no exploration noise; the executed rows."""
        obs, batch = self._observations(tensordict)
        cond = self.model.encode(obs)
        e = torch.randn((cond.shape[0], *self._chunk_shape()), generator=generator, dtype=cond.dtype).to(cond.device)
        chunk = self.model.sample(cond, e, self.num_steps)
        tensordict.set(self.action_key, self._unflatten(chunk[:, self.window], batch))
        return tensordict

    def deterministic_chunk(self, tensordict: TensorDictBase, model: nn.Module | None = None,
                            clamp: bool = False) -> tuple[Tensor, Tensor]:
        """Noise-free chunk ``a(obs, e=0)`` ``(N, horizon, A)`` with gradients, and the embedding.

        ``model`` defaults to this actor's network; the BC regulariser passes the frozen reference.
        Unclamped by default (the regulariser wants gradients everywhere).
        """
        obs, _ = self._observations(tensordict)
        net = self.model if model is None else model
        cond = net.encode(obs)
        z = cond.new_zeros(cond.shape[0], *self._chunk_shape())
        grid = time_grid(self.num_steps, device=cond.device, dtype=cond.dtype)
        for k in range(self.num_steps):
            z = net.step_mean(z, grid[k], grid[k + 1], cond)
        if clamp:
            z = z.clamp(-self.clip, self.clip)
        return z, cond

    # -- env compatibility ---------------------------------------------------------------------
    def check_env(self, env) -> None:
        """Raise a clear error if ``env``'s observation keys / shapes or action shape do not fit.

        ``env`` is a TorchRL env whose policy-facing action is the executed chunk
        ``(n_action_steps, action_dim)`` (see :func:`torchrl_ext.envs.make_dmpo_env`).
        """
        obs_spec = env.observation_spec
        keys = list(obs_spec.keys(True, True))
        nb = env.batch_dims
        for td_key, model_key in zip(self.observation_keys, self._model_keys, strict=True):
            if td_key not in keys:
                raise KeyError(
                    f"the policy reads observation {td_key!r} but the env provides {sorted(map(str, keys))}; "
                    "check the checkpoint's input features against the task (state vs pixels obs_type) or "
                    "pass observation_keys="
                )
            shape = tuple(obs_spec[td_key].shape[nb:])
            if model_key in self._image_keys:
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
                f"the env's action has shape {ashape}; DMPOActor emits chunks ({self.n_action_steps}, "
                f"{self.action_dim}): wrap the env with torchrl's MultiAction (make_dmpo_env does it)"
            )


class SampledNoisePolicy(TensorDictModuleBase):
    """The actor's policy as ``lerobot-eval`` runs the saved checkpoint (``e ~ N(0, I)`` from ``generator``,
    no exploration noise), as a TensorDict module for ``env.rollout``; see
    :meth:`DMPOActor.sampled_noise_action`."""

    def __init__(self, actor: DMPOActor, generator: torch.Generator | None = None):
        super().__init__()
        self.__dict__["_actor"] = actor  # not a submodule: this wrapper owns no parameters
        self.generator = generator
        self.in_keys, self.out_keys = list(actor.in_keys), [actor.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.__dict__["_actor"].sampled_noise_action(tensordict, generator=self.generator)


# ----------------------------------------------------------------------------- critic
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
    actor: DMPOActor,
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
    ndims = [(3 if k in actor._image_keys else 1) + hist for k in actor._model_keys]
    if use_policy_encoder:
        encoder = copy.deepcopy(actor.model.encoder).requires_grad_(True)
        net = _PreparedEncoder(encoder, actor._model_keys, cfg.n_obs_steps)
        in_dim = actor.model.encoder.out_dim
        module = DMPOValueNetwork(ndims, in_dim, hidden_sizes=hidden_sizes, activation=activation,
                                  encoder=net, encoder_keys=actor._model_keys)
    else:
        in_dim = sum(int(cfg.input_features[k].shape[0]) * cfg.n_obs_steps for k in actor._model_keys)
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
