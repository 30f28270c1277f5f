"""DDPM (Diffusion Policy's generator): epsilon prediction, DDPM and DDIM steps.

Conventions (README, "Maths conventions"): a discrete forward process over ``T`` training steps,
``z_s = sqrt(abar_s) a + sqrt(1 - abar_s) e`` for integer ``s in [0, T)`` with ``abar_s`` the
cumulative product of ``1 - beta``; the network ``eps(z, s)`` predicts ``e``. The velocity network
is shared with MeanFlow: it is called as ``u_fn(z, t, t)`` with the continuous time ``t = s / T``
(``h = t - r = 0``) and its output read as the noise prediction.

Schedules: ``squaredcos_cap_v2`` (the cosine schedule of Nichol & Dhariwal, Diffusion Policy's
default) and ``linear`` (``beta`` from 1e-4 to 0.02, the DDPM paper's). Both step rules predict
``x0 = (z - sqrt(1 - abar_s) eps) / sqrt(abar_s)``, clip it to the normalised action range (as
Diffusion Policy's ``clip_sample``), then

* DDPM (posterior ``q(z_prev | z_s, x0)``, "fixed small" variance):
  ``mean = sqrt(abar_prev) beta' / (1 - abar_s) x0 + sqrt(alpha') (1 - abar_prev) / (1 - abar_s) z``,
  ``std^2 = (1 - abar_prev) / (1 - abar_s) beta'`` with ``alpha' = abar_s / abar_prev = 1 - beta'``
  (``std = 0`` on the last step);
* DDIM: ``mean = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - std^2) eps``,
  ``std = eta sqrt((1 - abar_prev) / (1 - abar_s)) sqrt(1 - abar_s / abar_prev)``.

With ``K < T`` sampling steps the timesteps are ``s_k = (K - 1 - k) * (T // K)`` (``k = 0..K-1``;
"leading" spacing) and ``abar_prev`` is that of the next timestep (1 after the last).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .meanflow import VelocityFn

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
DIFFUSION_SAMPLERS = ("ddim", "ddpm")


@dataclass(frozen=True)
class DiffusionSchedule:
    """The forward process: ``num_train_steps`` betas of ``beta_schedule``."""

    num_train_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"

    def __post_init__(self) -> None:
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule={self.beta_schedule!r} is unknown; choose one of {BETA_SCHEDULES}")
        if self.num_train_steps < 2:
            raise ValueError(f"num_train_steps must be >= 2, got {self.num_train_steps}")

    def betas(self) -> Tensor:
        """``(T,)`` float64 betas."""
        return _betas(self.num_train_steps, self.beta_schedule).clone()

    def alphas_cumprod(self) -> Tensor:
        """``(T,)`` float64 ``abar_s``."""
        return _alphas_cumprod(self.num_train_steps, self.beta_schedule).clone()

    def timesteps(self, num_steps: int) -> list[int]:
        """The ``num_steps`` sampling timesteps, from noisiest to cleanest (``s_k = (K-1-k) * (T // K)``)."""
        if not 1 <= num_steps <= self.num_train_steps:
            raise ValueError(
                f"diffusion sampling needs 1 <= num_inference_steps <= num_train_steps={self.num_train_steps}, "
                f"got {num_steps}"
            )
        stride = self.num_train_steps // num_steps
        return [(num_steps - 1 - k) * stride for k in range(num_steps)]


# Computed once per (T, schedule): every training step and every sampling step reads them.
@functools.lru_cache(maxsize=16)
def _betas(T: int, beta_schedule: str) -> Tensor:
    if beta_schedule == "linear":
        return torch.linspace(1e-4, 0.02, T, dtype=torch.float64)

    def abar(x: float) -> float:
        return math.cos((x + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor([min(1 - abar((i + 1) / T) / abar(i / T), 0.999) for i in range(T)], dtype=torch.float64)


@functools.lru_cache(maxsize=16)
def _alphas_cumprod(T: int, beta_schedule: str) -> Tensor:
    return torch.cumprod(1.0 - _betas(T, beta_schedule), dim=0)


def ddpm_loss(
    eps_fn: VelocityFn,
    action: Tensor,
    schedule: DiffusionSchedule,
    *,
    noise: Tensor | None = None,
    timesteps: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Per-sample ``(B,)`` epsilon-prediction loss ``||eps(z_s, s) - e||^2`` with ``s ~ U{0..T-1}``."""
    b = action.shape[0]
    if noise is None:
        noise = torch.randn(action.shape, device=action.device, dtype=action.dtype, generator=generator)
    if timesteps is None:
        timesteps = torch.randint(0, schedule.num_train_steps, (b,), device=action.device, generator=generator)
    abar = _alphas_cumprod(schedule.num_train_steps, schedule.beta_schedule).to(
        device=action.device, dtype=action.dtype)[timesteps]
    shape = (b, *([1] * (action.dim() - 1)))
    z = abar.sqrt().view(shape) * action + (1 - abar).sqrt().view(shape) * noise
    t = timesteps.to(action.dtype) / schedule.num_train_steps
    return (eps_fn(z, t, t) - noise).pow(2).flatten(1).sum(dim=1)


def _abar_pair(schedule: DiffusionSchedule, s: int, s_prev: int) -> tuple[float, float]:
    abar = _alphas_cumprod(schedule.num_train_steps, schedule.beta_schedule)
    return float(abar[s]), (float(abar[s_prev]) if s_prev >= 0 else 1.0)


def predict_x0(z: Tensor, eps: Tensor, abar_s: float, clip: float | None) -> Tensor:
    x0 = (z - math.sqrt(1 - abar_s) * eps) / math.sqrt(abar_s)
    return x0 if clip is None else x0.clamp(-clip, clip)


def ddpm_step(eps: Tensor, z: Tensor, schedule: DiffusionSchedule, s: int, s_prev: int,
              clip: float | None = 1.0) -> tuple[Tensor, float]:
    """Mean and std of ``p(z_prev | z_s)`` (DDPM posterior with the clipped ``x0``); ``s_prev = -1``: the data."""
    abar_s, abar_prev = _abar_pair(schedule, s, s_prev)
    alpha = abar_s / abar_prev
    beta = 1 - alpha
    x0 = predict_x0(z, eps, abar_s, clip)
    mean = (math.sqrt(abar_prev) * beta / (1 - abar_s)) * x0 + (math.sqrt(alpha) * (1 - abar_prev) / (1 - abar_s)) * z
    var = (1 - abar_prev) / (1 - abar_s) * beta
    return mean, (math.sqrt(max(var, 1e-20)) if s > 0 else 0.0)


def ddim_step(eps: Tensor, z: Tensor, schedule: DiffusionSchedule, s: int, s_prev: int,
              clip: float | None = 1.0, eta: float = 0.0) -> tuple[Tensor, float]:
    """Mean and std of the DDIM step ``z_s -> z_prev`` (``eta = 0``: deterministic)."""
    abar_s, abar_prev = _abar_pair(schedule, s, s_prev)
    std = eta * math.sqrt((1 - abar_prev) / (1 - abar_s)) * math.sqrt(1 - abar_s / abar_prev)
    x0 = predict_x0(z, eps, abar_s, clip)
    mean = math.sqrt(abar_prev) * x0 + math.sqrt(max(1 - abar_prev - std**2, 0.0)) * eps
    return mean, std
