"""Random draws under data parallelism that match one process training on the global batch.

``lerobot-train`` seeds every rank alike, so a rank that drew its own noise would draw the same
numbers as every other rank for its i-th sample. Instead every rank draws for the global batch of
``world_size * n`` samples (the ranks' RNGs stay in lock-step) and keeps its rows ``[rank * n,
(rank + 1) * n)``; with equal local batches dealt in rank order (accelerate's sharding) these are
exactly the draws of one process on the global batch.
"""

from __future__ import annotations

import torch

__all__ = ["global_batch_rows"]


def global_batch_rows(n: int) -> tuple[int, slice] | None:
    """``(world_size * n, this rank's rows)`` inside a process group of more than one process, else ``None``."""
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return None
    rank = dist.get_rank()
    return dist.get_world_size() * n, slice(rank * n, (rank + 1) * n)
