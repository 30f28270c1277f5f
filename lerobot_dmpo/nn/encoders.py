"""Observation encoders: a state MLP and a small ViT with a convolutional patch stem."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from ..data_parallel import global_batch_rows


class StateEncoder(nn.Module):
    """MLP over a flattened observation history ``(B, n_obs_steps, D) -> (B, out_dim)``."""

    def __init__(self, in_dim: int, n_obs_steps: int, out_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim * n_obs_steps, hidden_dim),
            nn.Mish(),
            nn.Linear(hidden_dim, out_dim),
            nn.LayerNorm(out_dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x.flatten(1))


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """DrQ-style augmentation: replicate-pad by ``pad`` pixels and crop back at a random offset
    (one offset per image). ``images``: ``(N, C, H, W)``. Under data parallelism the offsets are this
    rank's rows of the global batch's (:mod:`lerobot_dmpo.data_parallel`), not a repeat of rank 0's."""
    if pad == 0:
        return images
    n, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    split = global_batch_rows(n)
    total, rows = split if split is not None else (n, slice(0, n))
    dx = torch.randint(0, 2 * pad + 1, (total,), device=images.device, generator=generator)[rows]
    dy = torch.randint(0, 2 * pad + 1, (total,), device=images.device, generator=generator)[rows]
    rows = (torch.arange(h, device=images.device)[None, :] + dy[:, None])[:, :, None]  # (N, H, 1)
    cols = (torch.arange(w, device=images.device)[None, :] + dx[:, None])[:, None, :]  # (N, 1, W)
    batch = torch.arange(n, device=images.device)[:, None, None]  # (N, 1, 1)
    return padded.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2).contiguous()  # (N, C, H, W)


VIT_STEMS = ("conv", "strided", "patchify")


def check_stem_patch_size(kind: str, patch_size: int) -> None:
    """Refuse a patch size the stem cannot make (``strided`` halves it twice: it must be even)."""
    if kind == "strided" and patch_size % 2:
        raise ValueError(f"`vit_stem`='strided' needs an even `vit_patch_size`, got {patch_size}")


def patch_stem(kind: str, channels: int, width: int, patch_size: int) -> nn.Module:
    """``(N, C, H, W) -> (N, width, H / p, W / p)`` patch tokens (``p = patch_size``; H, W multiples of p).

    ``conv``: a 3x3 convolution of ``width / 2`` channels at full resolution, then a p x p stride-p
    convolution (the default; at 64 x 64 it is ~95% of the encoder's training cost on a CPU).
    ``strided``: the 3x3 convolution at stride 2 (``width / 4`` channels), then a (p/2) x (p/2) stride-p/2
    one (p even). ``patchify``: ViT's linear patch embedding, one p x p stride-p convolution.
    """
    if kind == "conv":
        return nn.Sequential(nn.Conv2d(channels, width // 2, kernel_size=3, stride=1, padding=1), nn.GELU(),
                             nn.Conv2d(width // 2, width, kernel_size=patch_size, stride=patch_size))
    if kind == "strided":
        check_stem_patch_size(kind, patch_size)
        half, mid = patch_size // 2, max(width // 4, 1)
        return nn.Sequential(nn.Conv2d(channels, mid, kernel_size=3, stride=2, padding=1), nn.GELU(),
                             nn.Conv2d(mid, width, kernel_size=half, stride=half))
    if kind == "patchify":
        return nn.Conv2d(channels, width, kernel_size=patch_size, stride=patch_size)
    raise ValueError(f"vit_stem must be one of {VIT_STEMS}, got {kind!r}")


class SmallViT(nn.Module):
    """A compact ViT for low-resolution robot cameras.

    A stem (:func:`patch_stem`, two convolutions by default) turns ``(N, 3, H, W)`` into
    ``ceil(H/p) * ceil(W/p)`` patch tokens of width ``width`` (``p = patch_size``), learned position
    embeddings are added, ``depth`` pre-norm
    transformer layers mix them, and the tokens are mean-pooled and projected to ``out_dim``.
    A side that is not a multiple of ``p`` is replicate-padded on the bottom / right to the next
    multiple (84 -> 88 with ``p = 8``: an 11 x 11 grid), so every common camera size works as it is
    (84 x 84 Robomimic / LeRobot fixtures, 96 x 96 PushT, 64 x 64) and no pixel is cropped away.
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int],
        patch_size: int = 8,
        width: int = 128,
        depth: int = 1,
        heads: int = 4,
        out_dim: int = 128,
        stem: str = "conv",
    ):
        super().__init__()
        c, h, w = image_shape
        if h < patch_size or w < patch_size:
            raise ValueError(f"image size {h}x{w} is smaller than one patch (patch_size={patch_size})")
        self.pad_h, self.pad_w = -h % patch_size, -w % patch_size
        self.num_patches = ((h + self.pad_h) // patch_size) * ((w + self.pad_w) // patch_size)
        self.stem = patch_stem(stem, c, width, patch_size)
        self.pos_embed = nn.Parameter(torch.randn(1, self.num_patches, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d_model=width, nhead=heads, dim_feedforward=2 * width, dropout=0.0, activation="gelu",
            batch_first=True, norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(layer, num_layers=depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, out_dim)

    def forward(self, images: Tensor) -> Tensor:
        if self.pad_h or self.pad_w:
            images = F.pad(images, (0, self.pad_w, 0, self.pad_h), mode="replicate")
        tokens = self.stem(images).flatten(2).transpose(1, 2)  # (N, num_patches, width)
        tokens = self.transformer(tokens + self.pos_embed)
        return self.proj(self.norm(tokens).mean(dim=1))  # (N, out_dim)


class ObservationEncoder(nn.Module):
    """Encode every observation input of a policy into one conditioning vector.

    ``forward(obs)`` takes a dict of normalised tensors with a time axis:
    ``observation.state`` / ``observation.environment_state``: ``(B, n_obs_steps, D)`` and each
    camera ``observation.images.<cam>``: ``(B, n_obs_steps, C, H, W)``; it returns ``(B, out_dim)``.
    Cameras get one ViT each; the ViT features of all steps and the state embeddings are
    concatenated.
    """

    def __init__(
        self,
        *,
        state_dims: dict[str, int],
        image_shapes: dict[str, tuple[int, int, int]],
        n_obs_steps: int,
        state_embed_dim: int,
        image_embed_dim: int,
        vit_kwargs: dict,
        random_shift_pad: int = 0,
    ):
        super().__init__()
        self.state_keys = list(state_dims)
        self.image_keys = list(image_shapes)
        self.n_obs_steps = n_obs_steps
        self.random_shift_pad = random_shift_pad
        self.state_encoders = nn.ModuleDict(
            {_safe(k): StateEncoder(d, n_obs_steps, state_embed_dim) for k, d in state_dims.items()}
        )
        self.image_encoders = nn.ModuleDict(
            {_safe(k): SmallViT(shape, out_dim=image_embed_dim, **vit_kwargs) for k, shape in image_shapes.items()}
        )
        self.out_dim = len(state_dims) * state_embed_dim + len(image_shapes) * image_embed_dim * n_obs_steps

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        parts = [self.state_encoders[_safe(k)](obs[k]) for k in self.state_keys]
        for k in self.image_keys:
            img = obs[k]  # (B, T, C, H, W)
            b = img.shape[0]
            flat = img.flatten(0, 1)
            if self.training and self.random_shift_pad > 0:
                flat = random_shift(flat, self.random_shift_pad)
            parts.append(self.image_encoders[_safe(k)](flat).reshape(b, -1))  # (B, T * image_embed_dim)
        return torch.cat(parts, dim=-1)


def _safe(key: str) -> str:
    """ModuleDict keys may not contain dots."""
    return key.replace(".", "__")
