"""State-action critics ``Q(s, a)`` for DMPO's off-policy variant (MeanFlow Q-learning).

The critics are trained by :class:`torchrl_ext.objectives.MeanFlowQLoss` and saved inside the
``dmpo`` checkpoint, so that the LeRobot policy can act with value-guided best-of-K sampling
(``num_action_candidates`` one-step chunks, the one the critics value most is executed) under
``lerobot-eval``. Inputs are the policy's normalised state observations (all ``n_obs_steps``
frames of every state input, in ``DMPOModel.input_keys`` order) and the executed rows of the
chunk (``n_action_steps`` normalised actions), flattened and concatenated.
"""

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["CriticEnsemble", "CriticNet", "pick_best"]


def pick_best(values: Tensor, *candidates: Tensor) -> tuple[Tensor, ...]:
    """The selection step of value-guided best-of-K, shared by the LeRobot policy and the TorchRL loss.

    ``values`` ``(K, B)`` are the candidates' values; returns, per column ``b``, the highest value ``(B,)``
    followed by each ``candidates`` tensor ``(K, B, ...)`` at that candidate ``(B, ...)``.
    """
    if values.dim() != 2:
        raise ValueError(f"pick_best needs values of shape (K, B), got {tuple(values.shape)}")
    best = values.argmax(0)
    idx = torch.arange(values.shape[1], device=values.device)
    for c in candidates:
        if tuple(c.shape[:2]) != tuple(values.shape):
            raise ValueError(f"pick_best: candidates of shape {tuple(c.shape)} do not start with the values' "
                             f"(K, B) = {tuple(values.shape)}")
    return (values[best, idx], *(c[best, idx] for c in candidates))


class CriticNet(nn.Module):
    """One critic: an MLP (Linear -> LayerNorm -> ReLU per hidden layer; without the LayerNorm when
    ``layer_norm=False``) on ``cat(flatten(obs_1), ..., flatten(action_rows))`` -> ``(..., 1)``. The LayerNorm
    bounds the features the value head extrapolates from: without it the critics diverged in the online phase
    of MeanFlow Q-learning (see the README), as in other off-policy methods that add it (FQL's critics have it).

    ``forward(*inputs)``: the observation tensors then the executed rows ``(..., n_action_steps, A)``;
    the batch shape is read from the last input (everything after it is flattened).
    """

    def __init__(self, in_dim: int, hidden_dims: Sequence[int], layer_norm: bool = True):
        super().__init__()
        if in_dim < 1 or not hidden_dims or any(int(h) < 1 for h in hidden_dims):
            raise ValueError(f"CriticNet needs in_dim >= 1 and positive hidden_dims, got {in_dim}, {list(hidden_dims)}")
        self.in_dim, self.hidden_dims, self.layer_norm = int(in_dim), [int(h) for h in hidden_dims], bool(layer_norm)
        layers: list[nn.Module] = []
        width = self.in_dim
        for h in self.hidden_dims:
            layers += [nn.Linear(width, h), *([nn.LayerNorm(h)] if layer_norm else []), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, *inputs: Tensor) -> Tensor:
        batch = inputs[-1].shape[:-2]  # the action rows (n, A) end the inputs
        x = torch.cat([t.reshape(*batch, -1) for t in inputs], -1)
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"the critic takes {self.in_dim} input features, got {x.shape[-1]} "
                             f"(shapes {[tuple(t.shape) for t in inputs]})")
        return self.mlp(x)


class CriticEnsemble(nn.Module):
    """``num_critics`` independent :class:`CriticNet`; ``forward`` returns their values ``(num_critics, *batch)``."""

    def __init__(self, num_critics: int, in_dim: int, hidden_dims: Sequence[int], layer_norm: bool = True):
        super().__init__()
        if num_critics < 1:
            raise ValueError(f"num_critics must be >= 1, got {num_critics}")
        self.nets = nn.ModuleList(CriticNet(in_dim, hidden_dims, layer_norm) for _ in range(num_critics))

    def forward(self, obs: Sequence[Tensor], action_rows: Tensor) -> Tensor:
        return torch.stack([net(*obs, action_rows).squeeze(-1) for net in self.nets])
