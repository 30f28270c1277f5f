"""The ``dmpo`` LeRobot policy: a MeanFlow action-chunk generator with dispersive regularisation.

``DMPOPolicy`` is the thin LeRobot-facing layer (queues, ``select_action``, ``forward``, EMA);
``DMPOModel`` holds the networks and calls the maths in :mod:`lerobot_dmpo.generative`.
"""

import copy
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from .configuration_dmpo import DMPOConfig
from .data_parallel import global_batch_rows
from .generative.chain import Chain, make_chain
from .generative.diffusion import ddpm_loss
from .generative.dispersive import FeatureCapture, dispersive_loss
from .generative.flow import flow_matching_loss
from .generative.meanflow import meanflow_loss, sample_times
from .nn.critic import CriticEnsemble, pick_best
from .nn.encoders import ObservationEncoder
from .nn.velocity import ExplorationStd, ResidualMLPVelocity, Tangent, select_blocks


class DMPOModel(nn.Module):
    """Observation encoder + average-velocity network (+ the exploration std used by PPO).

    All tensors are normalised (the LeRobot processors do that). Observations carry a time axis:
    states ``(B, n_obs_steps, D)``, images ``(B, n_obs_steps, C, H, W)``; actions are chunks
    ``(B, horizon, action_dim)``.
    """

    def __init__(self, config: DMPOConfig):
        super().__init__()
        self.config = config
        state_dims = {}
        if config.robot_state_feature is not None:
            state_dims["observation.state"] = config.robot_state_feature.shape[0]
        for key, ft in (config.input_features or {}).items():
            if ft.type.name == "ENV":
                state_dims[key] = ft.shape[0]
        image_shapes = {k: tuple(ft.shape) for k, ft in config.image_features.items()}
        self.input_keys = [*state_dims, *image_shapes]
        self.state_dims = state_dims
        self.action_dim = config.action_feature.shape[0]
        self.encoder = ObservationEncoder(
            state_dims=state_dims,
            image_shapes=image_shapes,
            n_obs_steps=config.n_obs_steps,
            state_embed_dim=config.state_embed_dim,
            image_embed_dim=config.image_embed_dim,
            vit_kwargs={
                "patch_size": config.vit_patch_size, "width": config.vit_width,
                "depth": config.vit_depth, "heads": config.vit_heads, "stem": config.vit_stem,
            },
            random_shift_pad=config.random_shift_pad,
        )
        self.velocity = ResidualMLPVelocity(
            horizon=config.horizon,
            action_dim=self.action_dim,
            cond_dim=self.encoder.out_dim,
            hidden_dim=config.hidden_dim,
            num_blocks=config.num_blocks,
            time_embed_dim=config.time_embed_dim,
            dropout=config.dropout,
        )
        self.exploration_std = ExplorationStd(
            config.horizon, self.action_dim, self.encoder.out_dim,
            config.exploration_sigma_min, config.exploration_sigma_max,
        )
        use_hidden = config.dispersive_variant != "none" and config.dispersive_layer != "obs_embedding"
        self.capture = FeatureCapture(select_blocks(self.velocity.blocks, config.dispersive_layer)) if use_hidden else None

    @property
    def loss_cfg(self):
        """The MeanFlow objective of the current config (read at every loss call, never cached)."""
        return self.config.meanflow_loss_config()

    def encode(self, obs: dict[str, Tensor]) -> Tensor:
        """Observation embedding ``(B, cond_dim)``."""
        return self.encoder(obs)

    def u(
        self, z: Tensor, t: Tensor, r: Tensor, cond: Tensor, tangent: Tangent | None = None
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Average velocity over ``[r, t]``: ``(B, horizon, action_dim)`` (with a ``tangent``, also its
        derivative on some rows: :meth:`~lerobot_dmpo.nn.velocity.ResidualMLPVelocity.forward`)."""
        return self.velocity(z, t, r, cond, tangent)

    def chain(self, num_steps: int | None = None) -> Chain:
        """The sampling chain of the current config with ``num_steps`` (default: ``num_inference_steps``)
        network evaluations: MeanFlow jumps, Euler steps, DDIM or DDPM."""
        cfg = self.config
        schedule = cfg.diffusion_schedule() if cfg.generator == "diffusion" else None
        return make_chain(cfg.chain_kind, num_steps or cfg.num_inference_steps, schedule=schedule,
                          eta=cfg.ddim_eta, clip=cfg.clip_sample_range)

    def u_fn(self, cond: Tensor):
        """The network with the observation embedding closed over: ``u_fn(z, t, r)``."""
        def u_fn(z, t, r):
            return self.u(z, t, r, cond)
        return u_fn

    def generate_actions(self, obs: dict[str, Tensor], noise: Tensor | None = None, num_steps: int | None = None,
                         *, generator: torch.Generator | None = None, frozen: "DMPOModel | None" = None,
                         frozen_steps: int = 0) -> Tensor:
        """Normalised action chunk ``(B, horizon, action_dim)`` from noise in ``num_steps`` evaluations
        (DDPM draws its per-step noise from ``generator``); the first ``frozen_steps`` steps run
        ``frozen`` (a DPPO-fine-tuned policy's pre-trained network)."""
        cond = self.encode(obs)
        shape = (cond.shape[0], self.config.horizon, self.action_dim)
        if noise is None:
            noise = torch.randn(*shape, device=cond.device, dtype=cond.dtype)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"`noise` must have shape (B, horizon, action_dim) = {shape}, got {tuple(noise.shape)}")
        head = frozen.u_fn(frozen.encode(obs)) if frozen_steps else None
        return self.chain(num_steps).sample(self.u_fn(cond), noise, generator=generator, head_u_fn=head,
                                            head_steps=frozen_steps)

    def compute_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Per-sample BC loss ``(B,)`` = generator loss + lambda * dispersive loss, and diagnostics."""
        cfg = self.config
        actions = batch[ACTION]  # (B, horizon, action_dim)
        cond = self.encode(batch)
        capture = self.capture

        def u_fn(z, t, r, c, tangent=None):
            if capture is None:
                return self.u(z, t, r, c, tangent), []
            with capture.capture() as feats:
                out = self.u(z, t, r, c, tangent)
            return out, list(feats)

        draws = self._data_parallel_draws(actions)
        if cfg.generator in ("flow_matching", "diffusion"):
            feats: list[Tensor] = []

            def u_once(z, t, r):
                u, f = u_fn(z, t, r, cond)
                feats.extend(f)
                return u
            if cfg.generator == "diffusion":
                gen_loss = ddpm_loss(u_once, actions, cfg.diffusion_schedule(), **draws)
                info = {"ddpm_loss": gen_loss.detach().mean()}
            else:
                gen_loss = flow_matching_loss(u_once, actions, self.loss_cfg, **draws)
                info = {"fm_loss": gen_loss.detach().mean()}
        else:
            out = meanflow_loss(u_fn, actions, self.loss_cfg, has_aux=True, cond=cond, **draws)
            gen_loss, feats = out.loss, out.aux
            info = {"meanflow_loss": gen_loss.detach().mean(), "meanflow_mse": out.mse, "fm_loss": out.fm_mse}

        if cfg.dispersive_variant == "none":
            disp = torch.zeros((), device=actions.device)
        else:
            targets = [cond] if capture is None else feats
            disp = torch.stack([
                dispersive_loss(
                    f, cfg.dispersive_variant, tau=cfg.dispersive_tau, margin=cfg.dispersive_margin, normalize=True
                )
                for f in targets
            ]).mean()
        info["dispersive_loss"] = disp.detach()
        # The dispersive term is a batch statistic; spreading it over samples keeps mean(loss) exact.
        # Under data parallelism it is a statistic of this rank's batch (like BatchNorm without SyncBN):
        # the ranks' terms are averaged by DDP, which is not the term of the global batch.
        return gen_loss + cfg.dispersive_weight * disp, info

    def _data_parallel_draws(self, actions: Tensor) -> dict[str, Tensor]:
        """The noise and times of this rank's samples under data parallelism; ``{}`` in one process.

        Drawn for the global batch in the order the loss functions draw them, this rank's rows kept
        (:mod:`lerobot_dmpo.data_parallel`: otherwise every rank, seeded alike, would draw the same noise
        and ``(t, r)`` for its i-th sample).
        """
        cfg, b = self.config, actions.shape[0]
        split = global_batch_rows(b)
        if split is None:
            return {}
        n, rows = split
        kw = {"device": actions.device, "dtype": actions.dtype}
        noise = torch.randn((n, *actions.shape[1:]), **kw)[rows]
        if cfg.generator == "diffusion":
            steps = torch.randint(0, cfg.diffusion_train_steps, (n,), device=actions.device)[rows]
            return {"noise": noise, "timesteps": steps}
        t, r = sample_times(n, self.loss_cfg, **kw)
        if cfg.generator == "flow_matching":
            return {"noise": noise, "t": t[rows]}
        return {"noise": noise, "t": t[rows], "r": r[rows]}


class DMPOPolicy(PreTrainedPolicy):
    """Dispersive MeanFlow policy: one network evaluation per action chunk.

    Select actions with :meth:`select_action` (receding horizon over an action queue) or whole
    chunks with :meth:`predict_action_chunk`; train with ``lerobot-train --policy.type=dmpo``.
    """

    config_class = DMPOConfig
    name = "dmpo"

    def __init__(self, config: DMPOConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = DMPOModel(config)
        self.ema_model = copy.deepcopy(self.model).requires_grad_(False) if config.use_ema else None
        if self.ema_model is not None:
            # One config for both copies: changing e.g. `policy.config.num_inference_steps` at run time
            # changes how the policy acts (deepcopy would have given the EMA copy its own).
            self.ema_model.config = config
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self.critic: CriticEnsemble | None = None
        if config.num_critics:
            self.attach_critics(config.num_critics, config.critic_hidden_dims, config.critic_layer_norm)
        self.frozen_model: DMPOModel | None = None
        if config.frozen_chain_steps:
            self.frozen_model = self._frozen_copy()
        self._queues: dict[str, deque] = {}
        self.reset()

    # -- LeRobot API -------------------------------------------------------------------------
    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's loader, strict (every weight of this config must be in the file, no silent
        partial load), with errors that name the file; the processor files beside it are checked
        first (:func:`~lerobot_dmpo.processor_dmpo.check_saved_processors`) and the weights after
        (no NaN / inf), so a damaged checkpoint stops here, before anything acts with it."""
        from safetensors import SafetensorError

        from .processor_dmpo import check_saved_processors

        check_saved_processors(Path(model_file).parent)
        try:
            model = super()._load_as_safetensor(model, model_file, map_location, True)
            bad = [k for k, v in model.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()]
            if bad:
                raise ValueError(f"{model_file} holds NaN/inf weights ({bad[:3]}); the checkpoint is damaged")
            return model
        except SafetensorError as e:
            raise ValueError(
                f"{model_file} is not a readable safetensors file ({e}): the checkpoint is corrupted or "
                "incomplete; save or download it again"
            ) from e
        except RuntimeError as e:
            raise ValueError(f"the weights in {model_file} do not fit its dmpo config: {e}") from e

    def _frozen_copy(self) -> DMPOModel:
        frozen = copy.deepcopy(self.model).requires_grad_(False).eval()
        frozen.config = self.config
        return frozen

    def freeze_chain_head(self, steps: int) -> DMPOModel:
        """Make the first ``steps`` sampler steps run a frozen copy of the current network (DPPO
        fine-tunes only the last steps); kept when it exists (it is then the pre-trained network).
        Sets ``config.frozen_chain_steps``; the copy is saved with the checkpoint."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if self.frozen_model is None:
            self.frozen_model = self._frozen_copy()
        self.config.frozen_chain_steps = int(steps)
        return self.frozen_model

    @property
    def critic_in_dim(self) -> int:
        """Input features of a critic: every state input's ``n_obs_steps`` frames + the executed rows."""
        cfg = self.config
        return sum(self.model.state_dims.values()) * cfg.n_obs_steps + cfg.n_action_steps * self.model.action_dim

    def attach_critics(self, num_critics: int, hidden_dims, layer_norm: bool = True) -> CriticEnsemble:
        """Give the policy ``num_critics`` fresh critics (saved with the checkpoint; sets ``config.num_critics``,
        ``config.critic_hidden_dims`` and ``config.critic_layer_norm``). Used by MeanFlow Q-learning before it writes its trained critics."""
        if self.config.image_features:
            raise ValueError(f"the Q-learning critics take state observations only; this policy sees images "
                             f"{list(self.config.image_features)}")
        device = next(self.model.parameters()).device
        self.critic = CriticEnsemble(num_critics, self.critic_in_dim, hidden_dims, layer_norm).to(device)
        self.critic.requires_grad_(False)
        self.config.num_critics, self.config.critic_hidden_dims = int(num_critics), [int(h) for h in hidden_dims]
        self.config.critic_layer_norm = bool(layer_norm)
        return self.critic

    def critic_values(self, obs: dict[str, Tensor], action_rows: Tensor) -> Tensor:
        """The critics' values ``(num_critics, B)`` of the executed rows ``(B, n_action_steps, A)`` at the
        prepared observations ``obs`` (``(B, n_obs_steps, D)`` per state input)."""
        if self.critic is None:
            raise ValueError("this dmpo checkpoint holds no critics (num_critics=0); train them with dmpo-qlearn")
        return self.critic([obs[k] for k in self.model.input_keys], action_rows)

    def _best_of_k(self, model: "DMPOModel", obs: dict[str, Tensor], noise: Tensor | None, k: int) -> Tensor:
        """Value-guided best-of-K: ``k`` chunks per observation, the one with the highest mean critic value."""
        b = next(iter(obs.values())).shape[0]
        shape = (k, b, self.config.horizon, model.action_dim)
        if noise is not None and tuple(noise.shape) != shape:
            raise ValueError(f"with num_action_candidates={k} the noise must have shape (K, B, horizon, A) = {shape}, "
                             f"got {tuple(noise.shape)}")
        rep = {key: v.unsqueeze(0).expand(k, *v.shape).reshape(k * b, *v.shape[1:]) for key, v in obs.items()}
        flat_noise = None if noise is None else noise.reshape(k * b, *shape[2:])
        chunks = model.generate_actions(rep, noise=flat_noise, frozen=self.frozen_model,
                                        frozen_steps=self.config.frozen_chain_steps)
        start = self.config.n_obs_steps - 1
        rows = chunks[:, start : start + self.config.n_action_steps]
        q = self.critic_values(rep, rows).mean(0).reshape(k, b)
        return pick_best(q, chunks.reshape(k, b, *shape[2:]))[1]

    def get_optim_params(self):
        return self.model.parameters()

    @property
    def inference_model(self) -> DMPOModel:
        """The weights used to act: the EMA copy when enabled."""
        return self.ema_model if self.ema_model is not None else self.model

    def reset(self) -> None:
        """Clear observation and action queues; call on every ``env.reset()``."""
        self._queues = {k: deque(maxlen=self.config.n_obs_steps) for k in self.model.input_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self._held_noise: Tensor | None = None  # ``hold_noise``: this episode's e
        coeff = self.config.temporal_ensemble_coeff
        self._ensembler = None if coeff is None else ACTTemporalEnsembler(
            coeff, self.config.horizon - self.config.n_obs_steps + 1)

    @torch.no_grad()
    def update(self) -> None:
        """EMA step, called by ``lerobot-train`` after every optimiser step."""
        if self.ema_model is None:
            return
        n = int(self.ema_updates.item())
        decay = min(self.config.ema_decay, (1 + n) / (self.config.ema_warmup + n))
        for p_ema, p in zip(self.ema_model.parameters(), self.model.parameters(), strict=True):
            p_ema.lerp_(p.detach(), 1.0 - decay)
        self.ema_updates += 1

    @torch.no_grad()
    def sync_ema_from_model(self) -> None:
        """Make the EMA copy equal to the trained weights (after RL fine-tuning)."""
        if self.ema_model is not None:
            self.ema_model.load_state_dict(self.model.state_dict())

    def prepare_observation(self, batch: dict[str, Tensor], *, pad_history: bool = True) -> dict[str, Tensor]:
        """Pick the policy's inputs as ``(B, n_obs_steps, ...)`` and reject non-finite values.

        An input without the history axis is one frame: with ``n_obs_steps = 1`` the axis is added;
        with ``n_obs_steps > 1`` and ``pad_history`` the frame is repeated ``n_obs_steps`` times,
        which is what :meth:`select_action`'s queue holds at the first step of an episode (acting on
        one observation); training (``pad_history=False``) refuses it, since the dataset gives the
        history. A history axis of another length is refused.
        """
        obs, n = {}, self.config.n_obs_steps
        for key in self.model.input_keys:
            if key not in batch:
                raise KeyError(f"dmpo expects input `{key}` but the batch has keys {sorted(batch)}")
            x = batch[key]
            base_ndim = 4 if key in self.config.image_features else 2
            if x.ndim == base_ndim:
                if n > 1 and not pad_history:
                    raise ValueError(
                        f"`{key}` has shape {tuple(x.shape)}, no observation-history axis, but n_obs_steps={n}: "
                        f"give (B, {n}, ...) (a LeRobotDataset does with the policy's observation_delta_indices)"
                    )
                x = x.unsqueeze(1).expand(-1, n, *x.shape[1:])
            elif x.ndim != base_ndim + 1:
                raise ValueError(f"`{key}` must have {base_ndim} or {base_ndim + 1} dims, got shape {tuple(x.shape)}")
            elif x.shape[1] != n:
                raise ValueError(
                    f"`{key}` has {x.shape[1]} observation frames (shape {tuple(x.shape)}) but n_obs_steps={n}"
                )
            _check_finite(key, x)
            obs[key] = x
        return obs

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Normalised action chunk ``(B, horizon, action_dim)``.

        Uses the observation queues when ``select_action`` has filled them, else the batch itself
        (whose inputs may or may not carry the ``n_obs_steps`` axis). With ``num_action_candidates``
        K > 1 (a checkpoint with critics) it draws K chunks per observation and returns the one the
        critics value most (``noise``, if given, then has shape ``(K, B, horizon, action_dim)``).
        """
        if all(len(self._queues[k]) > 0 for k in self.model.input_keys) and self.model.input_keys:
            obs = {k: torch.stack(list(self._queues[k]), dim=1) for k in self.model.input_keys}
        else:
            obs = self.prepare_observation(batch)
        k = self.config.num_action_candidates
        if k > 1:
            return self._best_of_k(self.inference_model, obs, noise, k)
        steps = self.config.frozen_chain_steps
        return self.inference_model.generate_actions(obs, noise=noise, frozen=self.frozen_model, frozen_steps=steps)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action ``(B, action_dim)``; re-plans a chunk every ``n_action_steps`` calls."""
        for key in self.model.input_keys:
            if key not in batch:
                raise KeyError(f"dmpo expects input `{key}` but the observation has keys {sorted(batch)}")
            _check_finite(key, batch[key])
        self._queues = populate_queues(self._queues, {k: batch[k] for k in self.model.input_keys})
        if len(self._queues[ACTION]) == 0:
            if noise is None and self.config.hold_noise:
                noise = self._episode_noise(batch[self.model.input_keys[0]].shape[0])
            chunk = self.predict_action_chunk(batch, noise=noise)
            start = self.config.n_obs_steps - 1
            if self._ensembler is not None:  # a chunk per step; the action is the ensemble for this step
                return self._ensembler.update(chunk[:, start:])
            self._queues[ACTION].extend(chunk[:, start : start + self.config.n_action_steps].transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _episode_noise(self, b: int) -> Tensor:
        """This episode's initial noise for ``b`` envs (``(B, horizon, A)``, or ``(K, B, horizon, A)`` with
        best-of-K), drawn at the first chunk after ``reset`` (which clears it) and reused until the next one."""
        k = self.config.num_action_candidates
        shape = (b, self.config.horizon, self.model.action_dim)
        shape = (k, *shape) if k > 1 else shape
        if self._held_noise is None:
            p = next(self.inference_model.parameters())
            self._held_noise = torch.randn(shape, device=p.device, dtype=p.dtype)
        return self._held_noise

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """BC training loss. ``reduction="none"`` returns the per-sample loss ``(B,)``."""
        if ACTION not in batch:
            raise KeyError(f"dmpo training needs `{ACTION}` in the batch; got keys {sorted(batch)}")
        actions = batch[ACTION]
        expected = (self.config.horizon, self.model.action_dim)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(
                f"`{ACTION}` must have shape (B, horizon={expected[0]}, action_dim={expected[1]}), "
                f"got {tuple(actions.shape)}"
            )
        _check_finite(ACTION, actions)
        obs = self.prepare_observation(batch, pad_history=False)
        std = self.config.state_noise_std
        if std > 0 and self.training:  # new tensors: the caller's batch is left as it was
            obs = {k: v + std * torch.randn_like(v) if k not in self.config.image_features else v
                   for k, v in obs.items()}
        loss, info = self.model.compute_loss({**obs, ACTION: actions})
        logs = {k: float(v) for k, v in info.items()}
        if reduction == "none":
            return loss, logs
        if reduction != "mean":
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        return loss.mean(), logs


def _check_finite(key: str, x: Tensor) -> None:
    if x.is_floating_point() and not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"`{key}` contains {bad} NaN/inf values; check the dataset or the environment observation")
