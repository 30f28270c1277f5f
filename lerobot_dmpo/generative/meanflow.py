"""MeanFlow: learning the *average* velocity so one network evaluation maps noise to data.

Conventions (the single source of truth for the whole package, also in the README, "Maths conventions"):

* Path ``z_t = (1 - t) * a + t * e`` with ``e ~ N(0, I)``: ``t = 1`` is noise, ``t = 0`` is data,
  and the instantaneous velocity along it is ``v = dz/dt = e - a``.
* The network ``u(z, t, r)`` predicts the average velocity over ``[r, t]`` (``r <= t``):
  ``z_r = z_t - (t - r) * u(z_t, t, r)``.
* MeanFlow identity (differentiate ``(t - r) u = int_r^t v`` in ``t``):
  ``u = v - (t - r) * d/dt u(z_t, t, r)`` where the total derivative follows the path,
  i.e. it is the JVP of ``u`` along the tangent ``(dz/dt, dt/dt, dr/dt) = (v, 1, 0)``.

Everything here is pure torch (no LeRobot import) and works on any trailing action shape.
``u_fn`` is any callable ``u_fn(z, t, r) -> u`` with ``z`` of shape ``(B, *S)`` and ``t, r`` of
shape ``(B,)``; observation conditioning is closed over by the caller. The training loss may instead
be given the conditioning ``cond`` ``(B, ...)`` and a row-wise network ``u_fn(z, t, r, cond)`` (row ``i``
of ``u`` depends on row ``i`` of the inputs only) with its own tangent pass: it then evaluates
``du/dt`` only on the rows with ``r != t`` (see :func:`meanflow_target`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor, Tensor], Tensor]

TIME_SAMPLERS = ("logit_normal", "uniform", "uniform_interval")
TARGET_METHODS = ("jvp", "finite_difference")


@dataclass
class MeanFlowLossConfig:
    """Hyper-parameters of the MeanFlow training objective.

    Args:
        time_sampler: distribution of ``(t, r)``, one of ``TIME_SAMPLERS``: ``logit_normal`` and
            ``uniform`` sort two draws (``t = max``, ``r = min``); ``uniform_interval`` draws the
            interval length ``h = t - r ~ U(0, 1)`` and then ``t ~ U(h, 1)``.
        logit_normal_mean / logit_normal_std: parameters of ``sigmoid(N(mean, std))``.
        uniform_time_fraction: with ``logit_normal``, the fraction of the batch whose two raw times
            are uniform instead (a mixture: logit-normal's mass near the data, uniform's coverage of
            ``t`` near 1 and long intervals, which the one-step jump from ``t = 1`` needs).
        flow_ratio: fraction of the batch with ``r = t`` (plain flow-matching pairs). Policy
            papers use 0.5, the image MeanFlow paper 0.25.
        one_step_fraction: fraction of the batch trained on the one-step query itself,
            ``(t, r) = (1, 0)`` (``z = e``). Two logit-normal draws almost never give ``t - r`` near 1
            (``P(t - r > 0.9) < 1e-3`` with mean -0.4, std 1), so without it the one jump the policy
            makes at inference is an extrapolation of what was trained.
        target_method: ``"jvp"`` (exact, one forward-mode pass) or ``"finite_difference"``
            (central difference along ``(v, 1, 0)``; for backends without forward-mode AD).
        fd_eps: step of the central difference, in units of ``t``.
        adaptive_p / adaptive_c: adaptive weight ``w = sg(1 / (err + c) ** p)``; ``p = 0`` is MSE.
    """

    time_sampler: str = "logit_normal"
    logit_normal_mean: float = -0.4
    logit_normal_std: float = 1.0
    uniform_time_fraction: float = 0.0
    flow_ratio: float = 0.5
    one_step_fraction: float = 0.0
    target_method: str = "jvp"
    fd_eps: float = 1e-3
    adaptive_p: float = 0.5
    adaptive_c: float = 1e-3

    def __post_init__(self) -> None:
        if self.time_sampler not in TIME_SAMPLERS:
            raise ValueError(f"time_sampler={self.time_sampler!r} is unknown; choose one of {TIME_SAMPLERS}")
        if self.target_method not in TARGET_METHODS:
            raise ValueError(
                f"target_method={self.target_method!r} is unknown; choose one of {TARGET_METHODS}"
            )
        if not 0.0 <= self.uniform_time_fraction <= 1.0:
            raise ValueError(f"uniform_time_fraction must be in [0, 1], got {self.uniform_time_fraction}")
        if self.uniform_time_fraction > 0 and self.time_sampler != "logit_normal":
            raise ValueError(
                f"uniform_time_fraction={self.uniform_time_fraction} mixes uniform into the logit_normal sampler; "
                f"it has no effect with time_sampler={self.time_sampler!r} (set it to 0)"
            )
        if not 0.0 <= self.flow_ratio <= 1.0:
            raise ValueError(f"flow_ratio must be in [0, 1], got {self.flow_ratio}")
        if not 0.0 <= self.one_step_fraction <= 1.0 - self.flow_ratio:
            raise ValueError(
                f"one_step_fraction must be in [0, 1 - flow_ratio] = [0, {1.0 - self.flow_ratio}], "
                f"got {self.one_step_fraction}"
            )
        if self.logit_normal_std <= 0:
            raise ValueError(f"logit_normal_std must be > 0, got {self.logit_normal_std}")
        if self.fd_eps <= 0:
            raise ValueError(f"fd_eps must be > 0, got {self.fd_eps}")
        if self.adaptive_p < 0 or self.adaptive_c <= 0:
            raise ValueError(
                f"adaptive_p must be >= 0 and adaptive_c > 0, got p={self.adaptive_p}, c={self.adaptive_c}"
            )


def _bcast(x: Tensor, like: Tensor) -> Tensor:
    """Reshape a per-sample ``(B,)`` tensor so it broadcasts against ``like`` of shape ``(B, *S)``."""
    return x.reshape(x.shape[0], *([1] * (like.dim() - 1)))


def sample_times(
    batch_size: int,
    cfg: MeanFlowLossConfig,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Draw ``(t, r)`` with ``0 <= r <= t <= 1``, each ``(B,)``.

    Two independent times are drawn, sorted (``t = max``, ``r = min``); a ``flow_ratio`` fraction
    of the batch gets ``r = t`` and a disjoint ``one_step_fraction`` gets ``(t, r) = (1, 0)``.
    """
    shape = (batch_size, 2)
    if cfg.time_sampler == "logit_normal":
        raw = torch.randn(shape, device=device, dtype=dtype, generator=generator)
        times = torch.sigmoid(raw * cfg.logit_normal_std + cfg.logit_normal_mean)
        if cfg.uniform_time_fraction > 0:
            uniform = torch.rand(shape, device=device, dtype=dtype, generator=generator)
            pick = torch.rand(batch_size, 1, device=device, dtype=dtype, generator=generator) < cfg.uniform_time_fraction
            times = torch.where(pick, uniform, times)
    else:
        times = torch.rand(shape, device=device, dtype=dtype, generator=generator)
    if cfg.time_sampler == "uniform_interval":
        # interval length h ~ U(0, 1), then its end t ~ U(h, 1): every h as likely, up to the one jump h = 1
        h, frac = times.unbind(dim=1)
        t = h + (1.0 - h) * frac
        r = t - h
    else:
        t = times.max(dim=1).values
        r = times.min(dim=1).values
    u = torch.rand(batch_size, device=device, dtype=dtype, generator=generator)
    r = torch.where(u < cfg.flow_ratio, t, r)
    one_step = (u >= cfg.flow_ratio) & (u < cfg.flow_ratio + cfg.one_step_fraction)
    t = torch.where(one_step, torch.ones_like(t), t)
    r = torch.where(one_step, torch.zeros_like(r), r)
    return t, r


def interpolate(action: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """``z_t = (1 - t) a + t e`` for per-sample ``t`` of shape ``(B,)``."""
    tb = _bcast(t, action)
    return (1.0 - tb) * action + tb * noise


def meanflow_target(
    u_fn: VelocityFn,
    z: Tensor,
    t: Tensor,
    r: Tensor,
    v: Tensor,
    *,
    method: str = "jvp",
    fd_eps: float = 1e-3,
    has_aux: bool = False,
    cond: Tensor | None = None,
) -> tuple[Tensor, Tensor, Any]:
    """Prediction and stop-gradient MeanFlow target.

    Returns ``(u, u_tgt, aux)`` where ``u = u_fn(z, t, r)`` carries gradients and
    ``u_tgt = sg(v - (t - r) * du/dt)`` with ``du/dt`` the derivative along ``(v, 1, 0)``.

    Without ``cond``, ``u_fn(z, t, r)`` is evaluated on the whole batch: ``method="jvp"`` gets ``u``
    and ``du/dt`` from a single ``torch.func.jvp`` pass (the primal it returns is differentiable
    w.r.t. the parameters); ``method="finite_difference"`` uses
    ``(u(z + eps v, t + eps, r) - u(z - eps v, t - eps, r)) / (2 eps)`` and a separate primal.

    With ``cond`` (the per-sample conditioning), ``u_fn(z, t, r, cond)`` is a row-wise network and
    ``du/dt`` is computed only for the rows with ``r != t``: the others' ``(t - r) du/dt`` is zero,
    their target ``v``. ``u`` comes from one plain pass over the whole batch (the backward of a
    flow-matching step). ``jvp`` asks the network for its own tangent pass on those rows,
    ``u_fn(z, t, r, cond, tangent=(rows, v[rows], 1, 0)) -> (u, du)`` (see
    :meth:`~lerobot_dmpo.nn.velocity.ResidualMLPVelocity.forward`); ``finite_difference`` evaluates
    both shifts of those rows in one call (see :func:`_central_difference`). Loss and gradients are
    those of the whole-batch path.

    With ``has_aux=True``, ``u_fn`` returns ``(out, aux)`` (e.g. hooked hidden features for the
    dispersive loss); ``aux`` comes from the differentiable primal pass, unwrapped from the
    forward-mode transform. Otherwise ``aux`` is None.
    """
    if method not in TARGET_METHODS:
        raise ValueError(f"target method {method!r} is unknown; choose one of {TARGET_METHODS}")
    if method == "jvp" and cond is None:
        tangents = (v, torch.ones_like(t), torch.zeros_like(r))
        if has_aux:
            u, dudt, aux = torch.func.jvp(u_fn, (z, t, r), tangents, has_aux=True)
        else:
            (u, dudt), aux = torch.func.jvp(u_fn, (z, t, r), tangents), None
    elif method == "jvp":
        rows = (t != r).nonzero().squeeze(1)
        tangent = (rows, v[rows], torch.ones_like(t[rows]), torch.zeros_like(r[rows]))
        out = u_fn(z, t, r, cond, tangent=tangent)
        (u, du), aux = out if has_aux else (out, None)
        dudt = torch.zeros_like(v).index_copy_(0, rows, du)
    else:
        rng = _rng_state(z.device)
        out = u_fn(z, t, r) if cond is None else u_fn(z, t, r, cond)
        u, aux = out if has_aux else (out, None)
        dudt = _central_difference(u_fn, z, t, r, v, cond, fd_eps, rng, has_aux)
    u_tgt = (v - _bcast(t - r, z) * dudt).detach()
    return u, u_tgt, aux


@torch.no_grad()
def _central_difference(
    u_fn: Callable, z: Tensor, t: Tensor, r: Tensor, v: Tensor, cond: Tensor | None, eps: float, rng: Tensor,
    has_aux: bool,
) -> Tensor:
    """``(u(z + eps v, t + eps, r) - u(z - eps v, t - eps, r)) / (2 eps)`` after the primal pass that
    started from the RNG state ``rng``.

    The three calls must see one network: a random layer in training mode (dropout) would draw a new
    mask per call and the difference quotient would be mask noise / (2 eps). If the primal drew random
    numbers, each shift runs on the whole batch from ``rng``, so every draw (each dropout mask) is
    repeated exactly. If it drew none and ``cond`` makes ``u_fn`` row-wise, only the rows with
    ``r != t`` are evaluated (the others are multiplied by ``t - r = 0``), both shifts in one call.
    """
    def call(*args):
        out = u_fn(*args)
        return out[0] if has_aux else out

    if cond is not None and torch.equal(rng, _rng_state(z.device)):
        rows = (t != r).nonzero().squeeze(1)
        dudt = torch.zeros_like(v)
        if rows.numel():
            z_r, t_r, r_r, v_r, c_r = z[rows], t[rows], r[rows], v[rows], cond[rows]
            e_t = torch.full_like(t_r, eps)
            e_z = _bcast(e_t, z_r)
            shifted = call(torch.cat([z_r + e_z * v_r, z_r - e_z * v_r]), torch.cat([t_r + e_t, t_r - e_t]),
                           torch.cat([r_r, r_r]), torch.cat([c_r, c_r]))
            plus, minus = shifted.chunk(2)
            dudt.index_copy_(0, rows, (plus - minus) / (2.0 * e_z))
        return dudt
    extra = () if cond is None else (cond,)
    e_t = torch.full_like(t, eps)
    e_z = _bcast(e_t, z)
    _set_rng_state(z.device, rng)
    plus = call(z + e_z * v, t + e_t, r, *extra)
    _set_rng_state(z.device, rng)
    minus = call(z - e_z * v, t - e_t, r, *extra)
    return (plus - minus) / (2.0 * e_z)


def _rng_state(device: torch.device) -> Tensor:
    """The state of the generator random layers on ``device`` draw from (the default one)."""
    if device.type == "cuda":
        return torch.cuda.get_rng_state(device)
    return torch.get_rng_state()


def _set_rng_state(device: torch.device, state: Tensor) -> None:
    if device.type == "cuda":
        torch.cuda.set_rng_state(state, device)
    else:
        torch.set_rng_state(state)


def adaptive_weighted_loss(pred: Tensor, target: Tensor, p: float = 0.5, c: float = 1e-3) -> Tensor:
    """Per-sample ``(B,)`` loss ``sg(w) * err`` with ``err = ||pred - target||^2`` summed over
    all non-batch dims and ``w = 1 / (err + c) ** p``. ``p = 0`` is the plain summed squared error."""
    err = (pred - target).pow(2).flatten(1).sum(dim=1)
    if p == 0:
        return err
    weight = 1.0 / (err.detach() + c).pow(p)
    return weight * err


class MeanFlowLoss(NamedTuple):
    """Per-sample loss ``(B,)`` (the caller reduces), detached diagnostics, and ``u_fn``'s aux.

    ``mse``: unweighted error to the MeanFlow target. ``fm_mse``: plain flow-matching error
    ``||u(z, t, t) - v||^2`` on the ``r = t`` part of the batch (NaN if that part is empty).
    """

    loss: Tensor
    mse: Tensor
    fm_mse: Tensor
    aux: Any = None


def meanflow_loss(
    u_fn: VelocityFn,
    action: Tensor,
    cfg: MeanFlowLossConfig,
    *,
    noise: Tensor | None = None,
    t: Tensor | None = None,
    r: Tensor | None = None,
    generator: torch.Generator | None = None,
    has_aux: bool = False,
    cond: Tensor | None = None,
) -> MeanFlowLoss:
    """MeanFlow training loss for a batch of (normalized) actions ``(B, *S)``.

    Noise and times are drawn here unless given. See :func:`meanflow_target` for ``has_aux`` and
    ``cond``.
    """
    b = action.shape[0]
    if noise is None:
        noise = torch.randn(action.shape, device=action.device, dtype=action.dtype, generator=generator)
    if t is None or r is None:
        t, r = sample_times(b, cfg, device=action.device, dtype=action.dtype, generator=generator)
    z = interpolate(action, noise, t)
    v = noise - action
    u, u_tgt, aux = meanflow_target(
        u_fn, z, t, r, v, method=cfg.target_method, fd_eps=cfg.fd_eps, has_aux=has_aux, cond=cond
    )
    loss = adaptive_weighted_loss(u, u_tgt, cfg.adaptive_p, cfg.adaptive_c)
    with torch.no_grad():
        sq_err = (u - u_tgt).pow(2).flatten(1).sum(dim=1)
        fm = t == r
        fm_mse = sq_err[fm].mean() if fm.any() else torch.full((), float("nan"), device=action.device)
    return MeanFlowLoss(loss, sq_err.mean(), fm_mse, aux)


def time_grid(num_steps: int, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> Tensor:
    """``t_k = 1 - k / K`` for ``k = 0..K``: ``(K + 1,)`` from 1 (noise) to 0 (data)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    return torch.linspace(1.0, 0.0, num_steps + 1, device=device, dtype=dtype)


def meanflow_step(u_fn: VelocityFn, z: Tensor, t: float | Tensor, r: float | Tensor) -> Tensor:
    """One jump ``z_r = z_t - (t - r) u(z_t, t, r)`` for scalar or per-sample times."""
    b = z.shape[0]
    t_vec = torch.as_tensor(t, device=z.device, dtype=z.dtype).expand(b)
    r_vec = torch.as_tensor(r, device=z.device, dtype=z.dtype).expand(b)
    return z - _bcast(t_vec - r_vec, z) * u_fn(z, t_vec, r_vec)
