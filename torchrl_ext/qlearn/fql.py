"""FQL (Park et al., 2025) in the ``dmpo-qlearn`` loop: TorchRL's ``FQLLoss`` over flat observation and
action keys, FQL's MLPs, and the acting policy (the one-step student, its flat action cut into the executed
rows)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .config import FQL_ACTION_KEY, FQL_OBS_KEY, QLearnConfig

__all__ = ["FQLWeights", "add_fql_keys", "make_fql_parts"]


class _Flatten(torch.nn.Module):
    """Observations (any history axis) -> one flat vector per sample (FQL's MLPs read one key)."""

    def __init__(self, n_obs_dims: list[int]):
        super().__init__()
        self.n_obs_dims = n_obs_dims

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        flat = [x.reshape(*x.shape[: x.ndim - nd], -1) for x, nd in zip(xs, self.n_obs_dims, strict=True)]
        return torch.cat(flat, -1)


class _Rows(torch.nn.Module):
    """FQL's flat action ``(n_action_steps * A,)`` -> the executed rows ``(n_action_steps, A)`` the env takes."""

    def __init__(self, n: int, a: int):
        super().__init__()
        self.n, self.a = n, a

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*x.shape[:-1], self.n, self.a)


def _fql_mlp(in_dim: int, out_dim: int, hidden: list[int], layer_norm: bool = False) -> torch.nn.Module:
    """FQL's MLP (TorchRL's ``MLP``, which concatenates several inputs): GELU (then LayerNorm, for the
    critics), Xavier-uniform weights, zero biases."""
    from torchrl.modules import MLP

    def activation():
        gelu = torch.nn.GELU(approximate="tanh")
        return torch.nn.Sequential(gelu, torch.nn.LayerNorm(hidden[0], eps=1e-6)) if layer_norm else gelu

    if layer_norm and len(set(hidden)) != 1:
        raise ValueError(f"FQL's critic layers share one width (LayerNorm after each); got {hidden}")
    net = MLP(in_features=in_dim, out_features=out_dim, num_cells=list(hidden), activation_class=activation)
    for m in net.modules():
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.xavier_uniform_(m.weight)
            torch.nn.init.zeros_(m.bias)
    return net


def make_fql_parts(cfg: QLearnConfig, actor):
    """FQLLoss over flat observation / action keys, and its acting policy (student, flat -> rows)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import FlowMatchingPolicy, OneStepPolicy, ValueOperator
    from torchrl.objectives import FQLLoss

    c = actor.config
    obs_dim = sum(int(c.input_features[k].shape[0]) for k in actor.model_keys) * c.n_obs_steps
    act_dim = actor.n_action_steps * actor.action_dim
    flow = FlowMatchingPolicy(_fql_mlp(obs_dim + act_dim + 1, act_dim, cfg.fql_hidden_dims), act_dim,
                              cfg.fql_flow_steps, in_keys=[FQL_OBS_KEY], out_keys=[FQL_ACTION_KEY])
    student = OneStepPolicy(_fql_mlp(obs_dim + act_dim, act_dim, cfg.fql_hidden_dims), act_dim,
                            in_keys=[FQL_OBS_KEY], out_keys=[FQL_ACTION_KEY])
    critics = [ValueOperator(_fql_mlp(obs_dim + act_dim, 1, cfg.critic_hidden_dims, layer_norm=True),
                             in_keys=[FQL_OBS_KEY, FQL_ACTION_KEY], out_keys=["state_action_value"])
               for _ in range(cfg.num_critics)]
    loss = FQLLoss(flow, student, critics, num_qvalue_nets=cfg.num_critics, alpha=cfg.fql_alpha,
                   q_aggregation=cfg.q_aggregation, normalize_q_loss=cfg.normalize_q_loss)
    loss.set_keys(action=FQL_ACTION_KEY)
    n_dims = [1 if c.n_obs_steps == 1 else 2] * len(actor.observation_keys)
    flatten = TensorDictModule(_Flatten(n_dims), in_keys=list(actor.observation_keys), out_keys=[FQL_OBS_KEY])
    rows = TensorDictModule(_Rows(actor.n_action_steps, actor.action_dim), in_keys=[FQL_ACTION_KEY],
                            out_keys=[actor.action_key])
    acting = TensorDictSequential(flatten, student, rows)
    return loss, acting, flatten


def add_fql_keys(td: TensorDictBase, flatten, actor) -> TensorDictBase:
    """Flat observation (now and next) and flat executed rows, the keys FQLLoss reads."""
    flatten(td)
    flatten(td.get("next"))
    a = td.get(actor.action_key)
    td.set(FQL_ACTION_KEY, a.reshape(*a.shape[:-2], -1))
    return td


class FQLWeights(torch.nn.Module):
    """What an FQL checkpoint stores (``policy/model.safetensors``): the loss's flow, student and critics."""

    def __init__(self, loss):
        super().__init__()
        self.__dict__["loss"] = loss

    def state_dict(self, *args, **kwargs):
        return {k: v.detach().contiguous() for k, v in self.__dict__["loss"].state_dict().items()
                if isinstance(v, torch.Tensor)}

