"""Held-out evaluation, one function for every trainer and example.

Episode ``i`` runs on env seed ``seed + i`` with its sampling noise drawn from ``torch.manual_seed(seed + i)``
inside a forked RNG, so the training RNG stream does not depend on how often one evaluates, and every
policy of a run is scored on the same initial states. Trainers pass ``seed = held_out_seed(run seed)``:
disjoint from the seeds demonstrations are recorded with and from the training envs' seeds.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["Deterministic", "actor_policies", "evaluate"]


class Deterministic(TensorDictModuleBase):
    """``policy`` acting under TorchRL's deterministic exploration type (a checkpoint actor: ``e = 0`` and no
    exploration noise; a Gaussian: its mean)."""

    def __init__(self, policy):
        super().__init__()
        self.__dict__["_policy"] = policy  # not a submodule: the wrapper owns no parameters
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.__dict__["_policy"](tensordict)


def actor_policies(actor) -> dict[str, Any]:
    """The ways a PPO-trained actor is scored: ``eval`` deterministic and, for a checkpoint actor (DMPO,
    DPPO, FPO), ``eval_sampled``: as ``lerobot-eval`` runs the saved checkpoint (``e ~ N(0, I)``, no
    exploration noise)."""
    from ..actors import SampledNoisePolicy

    policies: dict[str, Any] = {"eval": Deterministic(actor)}
    if hasattr(actor, "sampled_noise_action"):
        policies["eval_sampled"] = SampledNoisePolicy(actor)
    return policies


@torch.no_grad()
def evaluate(policies: Mapping[str, Any] | Any, env, num_episodes: int, seed: int) -> dict[str, float]:
    """``<name>_success``, ``<name>_return`` and ``<name>_decisions`` (policy calls per episode) of each
    named policy over ``num_episodes`` episodes of the unbatched ``env``.

    ``policies``: ``{name: TensorDict policy}``, or an actor, scored as :func:`actor_policies` says."""
    if not isinstance(policies, Mapping):
        policies = actor_policies(policies)
    out: dict[str, float] = {}
    for name, policy in policies.items():
        successes, returns, lengths = [], [], []
        for i in range(num_episodes):
            env.set_seed(seed + i)
            with torch.random.fork_rng():
                torch.manual_seed(seed + i)
                ro = env.rollout(100_000, policy, break_when_any_done=True)
            successes.append(bool(ro["next", "is_success"].any()))
            returns.append(float(ro["next", "reward"].sum()))
            lengths.append(int(ro.shape[-1]))
        out[f"{name}_success"] = sum(successes) / len(successes)
        out[f"{name}_return"] = sum(returns) / len(returns)
        out[f"{name}_decisions"] = sum(lengths) / len(lengths)
    return out
