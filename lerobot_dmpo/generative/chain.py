"""Every K-step sampling chain, written once: noise ``z_0 = e`` -> action ``z_K``.

A chain is a list of transitions ``z_{k+1} = mean_k(z_k) + std_k * n_k`` (``n_k ~ N(0, I)``), where
``mean_k`` calls the network once and ``std_k`` is the generator's own noise (0 for the ODE samplers
and DDIM with ``eta = 0``, the posterior std for DDPM). The LeRobot policy samples with
:meth:`Chain.sample`; the TorchRL actors walk :meth:`Chain.step` themselves and replace or bound
``std_k`` with their exploration noise (DMPO: a learned std; DPPO: ``max(std_k, min_std)``).

=================  ======================================================================
``meanflow``       ``t_k = 1 - k / K``; ``mean = z - (t_k - t_{k+1}) u(z, t_k, t_{k+1})``
``flow_matching``  same grid, Euler steps with the instantaneous velocity ``u(z, t_k, t_k)``
``ddpm`` / ``ddim`` timesteps of :class:`~lerobot_dmpo.generative.diffusion.DiffusionSchedule`
=================  ======================================================================

``u_fn(z, t, r)`` is the velocity network with the observation closed over (``(B,)`` times).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .diffusion import DiffusionSchedule, ddim_step, ddpm_step
from .flow import euler_step
from .meanflow import VelocityFn, meanflow_step, time_grid

CHAINS = ("meanflow", "euler", "ddpm", "ddim")


class Chain:
    """A K-step sampler. ``times[k]`` is the continuous time of the state ``z_k`` a step starts from
    (in ``[0, 1]``, 1 = noise), the input of the actors' exploration-std network."""

    kind: str = ""

    def __init__(self, num_steps: int, *, clip: float | None = 1.0):
        if not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        self.num_steps = int(num_steps)
        self.clip = clip

    @property
    def times(self) -> Tensor:
        raise NotImplementedError

    def step(self, u_fn: VelocityFn, z: Tensor, k: int) -> tuple[Tensor, float]:
        """Mean ``(B, *S)`` and generator std (a float) of transition ``k``."""
        raise NotImplementedError

    def sample(self, u_fn: VelocityFn, noise: Tensor, *, generator: torch.Generator | None = None,
               head_u_fn: VelocityFn | None = None, head_steps: int = 0) -> Tensor:
        """Run the chain from ``noise``, adding the generator's own noise (drawn from ``generator``), and
        clamp the result to ``[-clip, clip]``. The first ``head_steps`` steps call ``head_u_fn`` instead
        of ``u_fn`` (DPPO: the frozen pre-trained network before the fine-tuned steps)."""
        z = noise
        for k in range(self.num_steps):
            mean, std = self.step(head_u_fn if k < head_steps else u_fn, z, k)
            if std > 0:
                n = torch.randn(mean.shape, generator=generator, dtype=mean.dtype,
                                device=mean.device if generator is None else generator.device).to(mean.device)
                mean = mean + std * n
            z = mean
        return z if self.clip is None else z.clamp(-self.clip, self.clip)

    def mean_path(self, u_fn: VelocityFn, noise: Tensor, *, head_u_fn: VelocityFn | None = None,
                  head_steps: int = 0) -> Tensor:
        """The chain without any noise (each step's mean), unclamped; differentiable."""
        z = noise
        for k in range(self.num_steps):
            z, _ = self.step(head_u_fn if k < head_steps else u_fn, z, k)
        return z


class MeanFlowChain(Chain):
    kind = "meanflow"

    @property
    def times(self) -> Tensor:
        return time_grid(self.num_steps)[:-1]

    def step(self, u_fn, z, k):
        grid = time_grid(self.num_steps, device=z.device, dtype=z.dtype)
        return meanflow_step(u_fn, z, grid[k], grid[k + 1]), 0.0


class EulerChain(MeanFlowChain):
    kind = "euler"

    def step(self, u_fn, z, k):
        grid = time_grid(self.num_steps, device=z.device, dtype=z.dtype)
        return euler_step(u_fn, z, grid[k], grid[k + 1]), 0.0


class DiffusionChain(Chain):
    """DDPM or DDIM over the strided timesteps of ``schedule`` (see :mod:`.diffusion`)."""

    def __init__(self, num_steps: int, schedule: DiffusionSchedule, *, kind: str = "ddim", eta: float = 0.0,
                 clip: float | None = 1.0):
        super().__init__(num_steps, clip=clip)
        if kind not in ("ddpm", "ddim"):
            raise ValueError(f"diffusion sampler {kind!r} is unknown; choose ddpm or ddim")
        if eta < 0:
            raise ValueError(f"ddim eta must be >= 0, got {eta}")
        self.kind, self.schedule, self.eta = kind, schedule, float(eta)
        self.timesteps = schedule.timesteps(num_steps)

    @property
    def times(self) -> Tensor:
        return torch.tensor(self.timesteps, dtype=torch.float32) / self.schedule.num_train_steps

    def step(self, u_fn, z, k):
        s = self.timesteps[k]
        s_prev = self.timesteps[k + 1] if k + 1 < self.num_steps else -1
        t = torch.full((z.shape[0],), s / self.schedule.num_train_steps, device=z.device, dtype=z.dtype)
        eps = u_fn(z, t, t)
        if self.kind == "ddpm":
            return ddpm_step(eps, z, self.schedule, s, s_prev, self.clip)
        return ddim_step(eps, z, self.schedule, s, s_prev, self.clip, self.eta)


def make_chain(kind: str, num_steps: int, *, schedule: DiffusionSchedule | None = None, eta: float = 0.0,
               clip: float | None = 1.0) -> Chain:
    """The chain named ``kind`` (one of ``CHAINS``)."""
    if kind == "meanflow":
        return MeanFlowChain(num_steps, clip=clip)
    if kind == "euler":
        return EulerChain(num_steps, clip=clip)
    if kind in ("ddpm", "ddim"):
        if schedule is None:
            raise ValueError(f"the {kind} chain needs a DiffusionSchedule")
        return DiffusionChain(num_steps, schedule, kind=kind, eta=eta, clip=clip)
    raise ValueError(f"chain {kind!r} is unknown; choose one of {CHAINS}")
