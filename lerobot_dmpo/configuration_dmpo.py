"""Configuration of the ``dmpo`` LeRobot policy (Dispersive MeanFlow Policy Optimization)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

from .generative.diffusion import BETA_SCHEDULES, DIFFUSION_SAMPLERS, DiffusionSchedule
from .generative.dispersive import DISPERSIVE_VARIANTS
from .generative.meanflow import TARGET_METHODS, TIME_SAMPLERS, MeanFlowLossConfig
from .nn.encoders import VIT_STEMS, check_stem_patch_size

DISPERSIVE_LAYERS = ("obs_embedding", "early", "mid", "late", "all")
GENERATORS = ("meanflow", "flow_matching", "diffusion")
# `num_inference_steps` when it is not set: MeanFlow's one jump; flow matching and diffusion sample with
# the 10 steps the benchmarks use (a single Euler or denoising step of those generators acts badly).
DEFAULT_INFERENCE_STEPS = {"meanflow": 1, "flow_matching": 10, "diffusion": 10}


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"`{name}`={value!r} is not supported; choose one of {list(allowed)}")


def _check_positive(name: str, value: float, *, strict: bool = True) -> None:
    if (value <= 0) if strict else (value < 0):
        raise ValueError(f"`{name}` must be {'> 0' if strict else '>= 0'}, got {value}")


@PreTrainedConfig.register_subclass("dmpo")
@dataclass
class DMPOConfig(PreTrainedConfig):
    """Configuration of :class:`~lerobot_dmpo.modeling_dmpo.DMPOPolicy`.

    Inputs: any of ``observation.state``, ``observation.environment_state`` and one or more
    ``observation.images.*`` cameras (at least one of them). Output: ``action``.

    Args:
        n_obs_steps: observation history fed to the policy (current step and the ones before).
        horizon: length of the predicted action chunk.
        n_action_steps: actions of a chunk executed before re-planning (receding horizon);
            must satisfy ``n_action_steps <= horizon - n_obs_steps + 1``.
        normalization_mapping: normalisation per feature type. Actions are min-max normalised to
            ``[-1, 1]`` so the sampler's clamp is the true action range.
        generator: ``"meanflow"`` (DMPO: average velocity, one step), ``"flow_matching"`` (the same
            network trained on ``r = t`` only and sampled with Euler steps) or ``"diffusion"``
            (the same network as a DDPM noise predictor, Diffusion Policy's generator; it samples with
            10 strided DDPM steps by default). Same encoders, clamp and normalisation for all three.
        diffusion_train_steps / diffusion_beta_schedule: the DDPM forward process (``T`` steps;
            ``squaredcos_cap_v2`` cosine or ``linear`` betas).
        diffusion_sampler / ddim_eta: ``"ddpm"`` (the default: the posterior's noise at every step) or
            ``"ddim"`` (``eta = 0``: deterministic; ``eta = 1``: DDPM's noise with DDIM's mean). At 10 steps,
            100 held-out episodes of one checkpoint each: DDPM 81% / 86% (FetchPickAndPlace / PickCube), DDIM
            ``eta = 1`` 79% / 78%, DDIM ``eta = 0`` 59% / 65%; the deterministic ODE integrates the noise
            predictor's error.
        hidden_dim / num_blocks: width and number of residual blocks of the velocity MLP.
        time_embed_dim: size of the sinusoidal embeddings of ``t`` and ``h = t - r``.
        state_embed_dim: output size of the state / environment-state encoder MLP.
        dropout: dropout inside the residual blocks.
        vit_patch_size / vit_width / vit_depth / vit_heads: the small ViT image encoder (a conv stem
            makes ``vit_patch_size``-pixel patches; sides that are not multiples of it are padded).
        vit_stem: how the ViT makes its patch tokens: ``"conv"`` (a full-resolution 3x3 convolution,
            then the patch convolution), ``"strided"`` (the 3x3 one at stride 2) or ``"patchify"`` (one
            linear patch embedding); the last two train a 64x64 camera many times cheaper on a CPU
            (``examples/benchmarks/vit_stem_cost.py``), their success is not measured yet.
        image_embed_dim: per-camera output size of the ViT.
        random_shift_pad: pixels of random-shift augmentation on images during training (0: off).
        state_noise_std: std of Gaussian noise added to the (normalised, so in units of half the
            min-max range) state and environment-state inputs during BC training (0: off); a
            regulariser against memorising few demonstrations.
        time_sampler / logit_normal_mean / logit_normal_std: distribution of training times.
        uniform_time_fraction: with ``logit_normal``, the fraction of each batch drawn uniformly instead.
        flow_ratio: fraction of each batch trained with ``r = t`` (plain flow matching pairs).
        one_step_fraction: fraction of each batch trained on the one-step query ``(t, r) = (1, 0)``.
        target_method: ``"jvp"`` (exact) or ``"finite_difference"`` MeanFlow target.
        fd_eps: step of the finite-difference target.
        adaptive_loss_p / adaptive_loss_c: adaptive loss weight ``1 / (err + c) ** p`` (p=0: MSE).
        num_inference_steps: sampling steps at inference (1 = one network evaluation per chunk);
            ``None`` (the default) takes the generator's (:data:`DEFAULT_INFERENCE_STEPS`: ``meanflow`` 1,
            ``flow_matching`` 10, ``diffusion`` 10) and the saved ``config.json`` holds that integer, so a
            checkpoint keeps the steps it was saved with; a value set explicitly is kept.
        frozen_chain_steps: the first steps of the chain that run the frozen pre-trained network
            (``frozen_model``); set by DPPO fine-tuning of the last steps only, 0 otherwise.
        clip_sample_range: actions are clamped to ``[-range, range]`` in normalised units.
        hold_noise: ``select_action`` draws the initial noise ``e`` once per episode (at the first
            chunk after ``reset``) and reuses it for every chunk of the episode, so successive chunks
            come from the same draw instead of re-choosing among the demonstrations' strategies at each
            re-plan; ``False`` draws a fresh ``e`` per chunk. An explicit ``noise`` argument wins.
        temporal_ensemble_coeff: ``None`` executes ``n_action_steps`` actions of each chunk; a number
            re-plans at every step (needs ``n_action_steps=1``) and executes ACT's temporal ensemble of
            all chunks predicted for that step, weighted ``exp(-coeff * i)`` with ``i = 0`` the oldest
            (LeRobot's ``ACTTemporalEnsembler``; ACT uses 0.01).
        dispersive_variant: ``"none"`` (the default: on the state-observation benchmark tasks the
            term did not help at each task's best setting and cost 12 points on PickCube-v1; see the
            README's dispersive study) or one of ``infonce_l2`` (the DMPO paper's term), ``infonce_cosine``,
            ``hinge``, ``covariance``.
        dispersive_weight / dispersive_tau / dispersive_margin: lambda, temperature and hinge margin.
        dispersive_layer: where the features are taken: the observation embedding, or the first /
            middle / last / all residual blocks of the velocity network.
        use_ema / ema_decay / ema_warmup: exponential moving average of the weights (updated after
            every optimiser step, used for inference); the decay ramps up as
            ``min(ema_decay, (1 + n) / (ema_warmup + n))``.
        exploration_sigma_min / exploration_sigma_max: bounds of the learned exploration std used by
            PPO fine-tuning (normalised action units); unused in behaviour cloning.
        num_critics / critic_hidden_dims / critic_layer_norm: the state-action critics ``Q(s, a)`` the checkpoint holds
            (0: none; MeanFlow Q-learning, ``dmpo-qlearn``, writes them; state observations only).
        num_action_candidates: value-guided best-of-K when acting: draw K one-step chunks and
            execute the one the critics value most (mean over the ensemble); 1 = the plain policy
            sample. K > 1 needs ``num_critics >= 1``.
        optimizer_* / scheduler_*: presets used by ``lerobot-train``.
    """

    # Inputs / structure
    n_obs_steps: int = 2  # two frames: which strategy a multi-strategy demo is in (see README, BC study)
    horizon: int = 9  # the current step's 8 actions after the one history frame
    n_action_steps: int = 4
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    drop_n_last_frames: int | None = None  # default: horizon - n_action_steps - n_obs_steps + 1

    # Generator and velocity network
    generator: str = "meanflow"
    diffusion_train_steps: int = 100
    diffusion_beta_schedule: str = "squaredcos_cap_v2"
    diffusion_sampler: str = "ddpm"  # 10 steps: DDPM 81-86%, deterministic DDIM 59-65% (see the docstring)
    ddim_eta: float = 0.0
    hidden_dim: int = 256
    num_blocks: int = 3
    time_embed_dim: int = 64
    state_embed_dim: int = 128
    dropout: float = 0.0

    # Image encoder (small ViT)
    vit_patch_size: int = 8
    vit_width: int = 128
    vit_depth: int = 1
    vit_heads: int = 4
    vit_stem: str = "conv"
    image_embed_dim: int = 128
    random_shift_pad: int = 4
    state_noise_std: float = 0.0

    # MeanFlow objective (defaults are the maths module's, documented in MeanFlowLossConfig)
    time_sampler: str = MeanFlowLossConfig.time_sampler
    logit_normal_mean: float = MeanFlowLossConfig.logit_normal_mean
    logit_normal_std: float = MeanFlowLossConfig.logit_normal_std
    uniform_time_fraction: float = 0.25  # covers the one-step jump from t = 1 (README, BC study)
    flow_ratio: float = MeanFlowLossConfig.flow_ratio
    one_step_fraction: float = MeanFlowLossConfig.one_step_fraction
    target_method: str = MeanFlowLossConfig.target_method
    fd_eps: float = MeanFlowLossConfig.fd_eps
    adaptive_loss_p: float = MeanFlowLossConfig.adaptive_p
    adaptive_loss_c: float = MeanFlowLossConfig.adaptive_c

    # Inference
    num_inference_steps: int | None = None  # None: DEFAULT_INFERENCE_STEPS[generator], resolved in __post_init__
    frozen_chain_steps: int = 0
    clip_sample_range: float = 1.0
    hold_noise: bool = False
    temporal_ensemble_coeff: float | None = None

    # Dispersive regularisation
    dispersive_variant: str = "none"
    dispersive_weight: float = 0.5
    dispersive_tau: float = 0.5
    dispersive_margin: float = 1.0
    dispersive_layer: str = "obs_embedding"

    # Weight averaging
    use_ema: bool = True
    ema_decay: float = 0.995
    ema_warmup: int = 10

    # PPO fine-tuning exploration noise (used by torchrl_ext)
    exploration_sigma_min: float = 0.1  # [0.01, 0.2] did not move FetchPickAndPlace in our PPO probes
    exploration_sigma_max: float = 0.5

    # Q-learning critics (written by dmpo-qlearn) and best-of-K acting
    num_critics: int = 0
    critic_hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    critic_layer_norm: bool = True
    num_action_candidates: int = 1

    # Training presets
    optimizer_lr: float = 3e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 100

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("generator", self.generator, GENERATORS)
        if self.num_inference_steps is None:
            steps = DEFAULT_INFERENCE_STEPS[self.generator]
            if self.generator == "diffusion" and isinstance(self.diffusion_train_steps, int):
                steps = max(1, min(steps, self.diffusion_train_steps))  # a short forward process has fewer
            self.num_inference_steps = steps
        _check_choice("diffusion_beta_schedule", self.diffusion_beta_schedule, BETA_SCHEDULES)
        _check_choice("diffusion_sampler", self.diffusion_sampler, DIFFUSION_SAMPLERS)
        _check_choice("time_sampler", self.time_sampler, TIME_SAMPLERS)
        _check_choice("target_method", self.target_method, TARGET_METHODS)
        _check_choice("dispersive_variant", self.dispersive_variant, ("none", *DISPERSIVE_VARIANTS))
        _check_choice("dispersive_layer", self.dispersive_layer, DISPERSIVE_LAYERS)
        _check_choice("vit_stem", self.vit_stem, VIT_STEMS)
        for name in ("n_obs_steps", "horizon", "n_action_steps", "hidden_dim", "num_blocks", "time_embed_dim",
                     "state_embed_dim", "vit_patch_size", "vit_width", "vit_depth", "vit_heads",
                     "image_embed_dim", "num_inference_steps", "diffusion_train_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"`n_action_steps`={self.n_action_steps} must be <= horizon - n_obs_steps + 1 "
                f"= {self.horizon - self.n_obs_steps + 1}"
            )
        coeff = self.temporal_ensemble_coeff
        if coeff is not None and (isinstance(coeff, bool) or not isinstance(coeff, (int, float))
                                  or not math.isfinite(coeff)):
            raise ValueError(f"`temporal_ensemble_coeff` must be a finite number or None, got {coeff!r}")
        if coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                f"`temporal_ensemble_coeff`={coeff} re-plans at every step and needs "
                f"`n_action_steps`=1, got {self.n_action_steps}"
            )
        check_stem_patch_size(self.vit_stem, self.vit_patch_size)
        if self.vit_width % self.vit_heads:
            raise ValueError(f"`vit_width`={self.vit_width} must be divisible by `vit_heads`={self.vit_heads}")
        if not isinstance(self.frozen_chain_steps, int) or not 0 <= self.frozen_chain_steps < self.num_inference_steps:
            raise ValueError(
                f"`frozen_chain_steps`={self.frozen_chain_steps!r} must be an integer in [0, num_inference_steps="
                f"{self.num_inference_steps})"
            )
        if self.generator == "diffusion":
            self.diffusion_schedule().timesteps(self.num_inference_steps)  # 1 <= K <= T, else a clear error
        for name in ("dispersive_weight", "random_shift_pad", "dropout", "ddim_eta", "state_noise_std"):
            _check_positive(name, getattr(self, name), strict=False)
        for name in ("dispersive_tau", "dispersive_margin", "clip_sample_range", "optimizer_lr"):
            _check_positive(name, getattr(self, name))
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"`ema_decay` must be in [0, 1), got {self.ema_decay}")
        if not 0 < self.exploration_sigma_min < self.exploration_sigma_max:
            raise ValueError(
                "`exploration_sigma_min` and `exploration_sigma_max` must satisfy 0 < min < max, got "
                f"{self.exploration_sigma_min}, {self.exploration_sigma_max}"
            )
        if not isinstance(self.num_critics, int) or self.num_critics < 0:
            raise ValueError(f"`num_critics` must be an integer >= 0, got {self.num_critics!r}")
        if not self.critic_hidden_dims or any(not isinstance(h, int) or h < 1 for h in self.critic_hidden_dims):
            raise ValueError(f"`critic_hidden_dims` must be a non-empty list of positive integers, got "
                             f"{self.critic_hidden_dims!r}")
        if not isinstance(self.num_action_candidates, int) or self.num_action_candidates < 1:
            raise ValueError(f"`num_action_candidates` must be a positive integer, got {self.num_action_candidates!r}")
        if self.num_action_candidates > 1 and self.num_critics == 0:
            raise ValueError(
                f"`num_action_candidates`={self.num_action_candidates} (best-of-K) needs critics to rank the "
                "candidates, but `num_critics`=0: use a checkpoint written by dmpo-qlearn or set "
                "num_action_candidates=1"
            )
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = self.horizon - self.n_action_steps - self.n_obs_steps + 1
        # Validates the MeanFlow fields (range checks live with the maths).
        self.meanflow_loss_config()

    def diffusion_schedule(self) -> DiffusionSchedule:
        return DiffusionSchedule(self.diffusion_train_steps, self.diffusion_beta_schedule)

    @property
    def chain_kind(self) -> str:
        """The sampling chain of this generator (see :mod:`lerobot_dmpo.generative.chain`)."""
        if self.generator == "diffusion":
            return self.diffusion_sampler
        return "euler" if self.generator == "flow_matching" else "meanflow"

    def meanflow_loss_config(self) -> MeanFlowLossConfig:
        return MeanFlowLossConfig(
            time_sampler=self.time_sampler,
            logit_normal_mean=self.logit_normal_mean,
            logit_normal_std=self.logit_normal_std,
            uniform_time_fraction=self.uniform_time_fraction,
            flow_ratio=1.0 if self.generator == "flow_matching" else self.flow_ratio,
            one_step_fraction=0.0 if self.generator == "flow_matching" else self.one_step_fraction,
            target_method=self.target_method,
            fd_eps=self.fd_eps,
            adaptive_p=self.adaptive_loss_p,
            adaptive_c=self.adaptive_loss_c,
        )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if self.action_feature is None:
            raise ValueError(
                "dmpo needs an `action` output feature (FeatureType.ACTION, shape (action_dim,)); "
                f"got output_features={list((self.output_features or {}).keys())}"
            )
        if self.robot_state_feature is None and self.env_state_feature is None and not self.image_features:
            raise ValueError(
                "dmpo needs at least one input among `observation.state`, `observation.environment_state` "
                f"and `observation.images.*`; got input_features={list((self.input_features or {}).keys())}"
            )
        if self.num_critics and self.image_features:
            raise ValueError(
                f"`num_critics`={self.num_critics}: the Q-learning critics take state observations only, but the "
                f"policy sees images {list(self.image_features)}; set num_critics=0"
            )
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3:
                raise ValueError(f"image feature `{key}` must have shape (C, H, W), got {ft.shape}")
            _, h, w = ft.shape
            if min(h, w) < self.vit_patch_size:
                raise ValueError(
                    f"image feature `{key}` has size {h}x{w}, smaller than one ViT patch "
                    f"(`vit_patch_size`={self.vit_patch_size}); set --policy.vit_patch_size to at most {min(h, w)}"
                )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
