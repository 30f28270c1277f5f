"""Average-velocity networks ``u(z, t, r | obs)`` and the small nets used around them."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ``(rows, dz, dt, dr)``: batch rows (an index tensor) and the tangents of ``z[rows]``, ``t[rows]``, ``r[rows]``.
Tangent = tuple[Tensor, Tensor, Tensor, Tensor]


def _mish_tangent(pre: Tensor, d: Tensor) -> Tensor:
    """Derivative of ``mish`` at ``pre`` along ``d``: elementwise, so it is mish's backward applied to ``d``."""
    return torch.ops.aten.mish_backward(d, pre)


def _layer_norm_tangent(x: Tensor, dx: Tensor, eps: float, weight: Tensor | None) -> Tensor:
    """Derivative of ``layer_norm(x)`` over the last dim along ``dx``:
    ``(dx - mean(dx) - x_hat * mean(dx * x_hat)) / sigma`` (times the affine weight, if any)."""
    centred = x - x.mean(-1, keepdim=True)
    rstd = torch.rsqrt(centred.pow(2).mean(-1, keepdim=True) + eps)
    x_hat = centred * rstd
    d = (dx - dx.mean(-1, keepdim=True) - x_hat * (dx * x_hat).mean(-1, keepdim=True)) * rstd
    return d if weight is None else d * weight


class SinusoidalEmbedding(nn.Module):
    """``(B,)`` scalars in ``[0, 1]`` -> ``(B, dim)`` sin/cos features, frequencies ``1..max_freq``.

    The MeanFlow target contains ``du/dt``, which a high-frequency embedding (the DiT-style
    ``max_freq = 1000``) inflates by the same factor and turns into target noise; with short CPU
    training budgets low frequencies give a far cleaner one-step sampler.
    """

    def __init__(self, dim: int, max_freq: float = 10.0):
        super().__init__()
        if dim % 2:
            raise ValueError(f"embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(math.log(max_freq) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        angles = x[:, None] * self.freqs.to(x.dtype)[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)

    def tangent(self, x: Tensor, dx: Tensor) -> Tensor:
        """Derivative of ``forward(x)`` along ``dx`` ``(B,)``: ``(B, dim)``."""
        freqs = self.freqs.to(x.dtype)[None, :]
        angles, scaled = x[:, None] * freqs, dx[:, None] * freqs
        return torch.cat([angles.cos() * scaled, -angles.sin() * scaled], dim=-1)


class ResidualBlock(nn.Module):
    """Pre-norm MLP block with FiLM (scale/shift) conditioning: ``x + W2 act(W1 film(LN(x)))``."""

    def __init__(self, dim: int, cond_dim: int, dropout: float = 0.0):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.film = nn.Linear(cond_dim, 2 * dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.Mish(), nn.Dropout(dropout), nn.Linear(2 * dim, dim))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(
        self, x: Tensor, cond: Tensor, tangent: tuple[Tensor, Tensor, Tensor] | None = None
    ) -> Tensor | tuple[Tensor, Tensor]:
        """The block's output; with ``tangent = (rows, dx, dcond)`` also its derivative on ``rows`` along
        ``(dx, dcond)``, without gradients (see :meth:`ResidualMLPVelocity.forward`)."""
        lin1, act, drop, lin2 = self.mlp
        scale, shift = self.film(cond).chunk(2, dim=-1)
        normed = self.norm(x)
        pre = lin1(normed * (1 + scale) + shift)
        h = act(pre)
        # Dropout as an explicit mask (the same draws as `drop(h)`), so the tangent sees the primal's mask.
        mask = drop(torch.ones_like(h)) if drop.training and drop.p > 0 else None
        out = x + lin2(h if mask is None else h * mask)
        if tangent is None:
            return out
        rows, dx, dcond = tangent
        with torch.no_grad():
            dscale, dshift = F.linear(dcond, self.film.weight).chunk(2, dim=-1)
            dnormed = _layer_norm_tangent(x[rows], dx, self.norm.eps, None)
            dh = _mish_tangent(pre[rows], F.linear(dnormed * (1 + scale[rows]) + normed[rows] * dscale + dshift,
                                                   lin1.weight))
            return out, dx + F.linear(dh if mask is None else dh * mask[rows], lin2.weight)


class ResidualMLPVelocity(nn.Module):
    """Average-velocity network for action chunks.

    ``forward(z, t, r, cond)``: ``z`` ``(B, horizon, action_dim)``, ``t`` and ``r`` ``(B,)``,
    ``cond`` ``(B, cond_dim)`` (the observation embedding) -> ``u`` ``(B, horizon, action_dim)``.
    Time enters as embeddings of ``t`` and ``h = t - r`` (``h = 0``: instantaneous velocity).
    The residual blocks are exposed as ``self.blocks`` so the dispersive loss can hook them.
    Rows are independent (LayerNorm, no batch statistics): row ``i`` of ``u`` depends on row ``i`` of
    the inputs only, so any subset of a batch may be evaluated on its own.
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        cond_dim: int,
        hidden_dim: int = 256,
        num_blocks: int = 3,
        time_embed_dim: int = 64,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.t_embed = SinusoidalEmbedding(time_embed_dim)
        self.h_embed = SinusoidalEmbedding(time_embed_dim)
        film_dim = hidden_dim
        self.cond_mlp = nn.Sequential(
            nn.Linear(2 * time_embed_dim + cond_dim, film_dim), nn.Mish(), nn.Linear(film_dim, film_dim)
        )
        self.in_proj = nn.Linear(horizon * action_dim + film_dim, hidden_dim)
        self.blocks = nn.ModuleList([ResidualBlock(hidden_dim, film_dim, dropout) for _ in range(num_blocks)])
        self.out_norm = nn.LayerNorm(hidden_dim)
        self.out_proj = nn.Linear(hidden_dim, horizon * action_dim)

    def forward(
        self, z: Tensor, t: Tensor, r: Tensor, cond: Tensor, tangent: Tangent | None = None
    ) -> Tensor | tuple[Tensor, Tensor]:
        """``u`` ``(B, horizon, action_dim)``; with ``tangent = (rows, dz, dt, dr)`` the pair ``(u, du)``.

        ``du`` ``(len(rows), horizon, action_dim)`` is the derivative (JVP) of ``u[rows]`` along the
        tangent ``(dz, dt, dr)`` of ``(z[rows], t[rows], r[rows])``, ``cond`` held fixed: each layer's
        derivative is applied beside the primal pass, for those rows only and without gradients (it
        feeds a stop-gradient target). ``u`` comes from the one primal pass, so its backward is that of
        a plain forward. Forward-mode autodiff (``torch.func.jvp``) gives the same ``du`` at several
        times the cost on CPU (docs/bc_step_cost.md).
        """
        lin0, act, lin1 = self.cond_mlp
        pre = lin0(torch.cat([self.t_embed(t), self.h_embed(t - r), cond], dim=-1))
        c = lin1(act(pre))
        x = self.in_proj(torch.cat([z.flatten(1), c], dim=-1))
        if tangent is None:
            for block in self.blocks:
                x = block(x, c)
            return self.out_proj(self.out_norm(x)).view(z.shape[0], self.horizon, self.action_dim)
        rows, dz, dt, dr = tangent
        with torch.no_grad():
            t_rows, h_rows = t[rows], t[rows] - r[rows]
            dtime = torch.cat([self.t_embed.tangent(t_rows, dt), self.h_embed.tangent(h_rows, dt - dr)], dim=-1)
            dc = F.linear(_mish_tangent(pre[rows], F.linear(dtime, lin0.weight[:, : dtime.shape[1]])), lin1.weight)
            dx = F.linear(torch.cat([dz.flatten(1), dc], dim=-1), self.in_proj.weight)
        for block in self.blocks:
            x, dx = block(x, c, (rows, dx, dc))
        u = self.out_proj(self.out_norm(x)).view(z.shape[0], self.horizon, self.action_dim)
        with torch.no_grad():
            du = F.linear(_layer_norm_tangent(x[rows], dx, self.out_norm.eps, self.out_norm.weight),
                          self.out_proj.weight)
        return u, du.view(rows.shape[0], self.horizon, self.action_dim)


def select_blocks(blocks: nn.ModuleList, which: str) -> list[nn.Module]:
    """Residual blocks named by a dispersive-layer choice: ``early`` / ``mid`` / ``late`` / ``all``."""
    if which == "early":
        return [blocks[0]]
    if which == "mid":
        return [blocks[len(blocks) // 2]]
    if which == "late":
        return [blocks[-1]]
    if which == "all":
        return list(blocks)
    raise ValueError(f"dispersive layer {which!r} is unknown; choose early, mid, late or all")


class ExplorationStd(nn.Module):
    """Learned exploration std ``sigma(z, obs, t)`` bounded in ``[sigma_min, sigma_max]``.

    ``forward(z, cond, t)``: ``z`` ``(B, horizon, action_dim)`` (the current chain state; the initial
    noise for one step), ``cond`` ``(B, cond_dim)``, ``t`` ``(B,)`` -> std ``(B, horizon, action_dim)``.
    Initialised at the middle of the range in log space.
    """

    def __init__(
        self, horizon: int, action_dim: int, cond_dim: int, sigma_min: float, sigma_max: float,
        hidden_dim: int = 128, time_embed_dim: int = 32,
    ):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.set_bounds(sigma_min, sigma_max)
        self.t_embed = SinusoidalEmbedding(time_embed_dim)
        self.net = nn.Sequential(
            nn.Linear(horizon * action_dim + cond_dim + time_embed_dim, hidden_dim), nn.Mish(),
            nn.Linear(hidden_dim, horizon * action_dim),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def set_bounds(self, sigma_min: float, sigma_max: float) -> None:
        """Change the range; the std keeps its relative (log-space) position inside it."""
        if not 0 < sigma_min < sigma_max:
            raise ValueError(f"need 0 < sigma_min < sigma_max, got {sigma_min}, {sigma_max}")
        self.log_min, self.log_max = math.log(sigma_min), math.log(sigma_max)

    def forward(self, z: Tensor, cond: Tensor, t: Tensor) -> Tensor:
        raw = self.net(torch.cat([z.flatten(1), cond, self.t_embed(t)], dim=-1))
        frac = torch.sigmoid(raw).view(z.shape[0], self.horizon, self.action_dim)
        return torch.exp(self.log_min + (self.log_max - self.log_min) * frac)
