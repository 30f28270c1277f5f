"""Dispersive regularisation: batch-wise repulsion of intermediate representations.

A "contrastive loss without positives". Given features ``h`` of shape ``(B, ...)``
(flattened to ``(B, D)``), every variant is minimised when the batch is spread out:

=============== =================================================================
infonce_l2      ``log mean_{i != j} exp(-||h_i - h_j||^2 / (D tau))``
infonce_cosine  ``log mean_{i != j} exp(cos(h_i, h_j) / tau)``
hinge           ``mean_{i != j} max(0, margin - ||h_i - h_j|| / sqrt(D))^2``
covariance      ``sum_{k != l} C_kl^2 / D`` with ``C`` the covariance of standardised features
=============== =================================================================

Distances are per dimension (divided by ``D``) so ``tau`` and ``margin`` do not depend on the
width. With ``normalize=True`` each feature vector is first standardised (zero mean, unit variance
over its ``D`` entries, as a LayerNorm without affine): the loss then measures how the *directions*
spread and cannot be lowered by inflating the scale of the activations, which a following
normalisation layer would undo for free.

Only the ``i != j`` pairs enter: they are *selected* (not masked with a large negative number and
then clamped, which lets the self-pairs dominate and silently removes most of the gradient).
A batch of one has no pairs and gives a zero loss that is still connected to the graph.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

DISPERSIVE_VARIANTS = ("infonce_l2", "infonce_cosine", "hinge", "covariance")


def _off_diagonal(mat: Tensor) -> Tensor:
    """The ``B * (B - 1)`` off-diagonal entries of a ``(B, B)`` matrix, flattened."""
    b = mat.shape[0]
    mask = ~torch.eye(b, dtype=torch.bool, device=mat.device)
    return mat[mask]


def _pairwise_sq_dist(h: Tensor) -> Tensor:
    """``(B, B)`` squared Euclidean distances, exact zero on the diagonal."""
    sq = h.pow(2).sum(dim=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * h @ h.T
    return d2.clamp_min(0.0)


def dispersive_loss(
    features: Tensor,
    variant: str = "infonce_l2",
    *,
    tau: float = 0.5,
    margin: float = 1.0,
    normalize: bool = False,
    eps: float = 1e-8,
) -> Tensor:
    """Scalar dispersive loss of a batch of features ``(B, ...)``; see the module docstring."""
    if variant not in DISPERSIVE_VARIANTS:
        raise ValueError(f"dispersive variant {variant!r} is unknown; choose one of {DISPERSIVE_VARIANTS}")
    h = features.flatten(1)
    b, d = h.shape
    if b < 2:
        return h.sum() * 0.0
    if normalize:
        h = torch.nn.functional.layer_norm(h, (d,), eps=1e-5)
    if variant == "infonce_l2":
        logits = -_off_diagonal(_pairwise_sq_dist(h)) / (d * tau)
        return torch.logsumexp(logits, dim=0) - math.log(logits.numel())
    if variant == "infonce_cosine":
        hn = h / h.norm(dim=1, keepdim=True).clamp_min(eps)
        logits = _off_diagonal(hn @ hn.T) / tau
        return torch.logsumexp(logits, dim=0) - math.log(logits.numel())
    if variant == "hinge":
        dist = (_off_diagonal(_pairwise_sq_dist(h)) / d + eps).sqrt()
        return (margin - dist).clamp_min(0.0).pow(2).mean()
    # covariance: decorrelate feature dimensions over the batch
    z = (h - h.mean(dim=0)) / (h.std(dim=0) + 1e-4)
    cov = z.T @ z / (b - 1)
    return _off_diagonal(cov).pow(2).sum() / d


class FeatureCapture:
    """Collects the outputs of chosen modules during a forward pass.

    Hooks exist only inside :meth:`capture`, so inference pays nothing::

        cap = FeatureCapture([net.blocks[0], net.blocks[-1]])
        with cap.capture() as feats:
            net(x)
        loss = sum(dispersive_loss(f) for f in feats)
    """

    def __init__(self, modules: Iterable[nn.Module]):
        self.modules = list(modules)
        if not self.modules:
            raise ValueError("FeatureCapture needs at least one module to hook")

    @contextmanager
    def capture(self) -> Iterator[list[Tensor]]:
        feats: list[Tensor] = []

        def hook(_module: nn.Module, _inputs: tuple, output: Tensor | tuple) -> None:
            feats.append(output[0] if isinstance(output, tuple) else output)

        handles = [m.register_forward_hook(hook) for m in self.modules]
        try:
            yield feats
        finally:
            for h in handles:
                h.remove()
