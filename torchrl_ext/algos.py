"""The fine-tuning algorithms of ``dmpo-finetune``, one entry each: which checkpoints it fine-tunes, how its
actor and its loss are built. Adding an algorithm is one :class:`Algorithm` here and its objective file in
:mod:`torchrl_ext.objectives`.

Light on purpose (the builders import torch when called): the option checks of ``dmpo-finetune`` read it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["ALGORITHMS", "Algorithm", "algorithms_for", "get_algorithm", "register_algorithm"]


@dataclass(frozen=True)
class Algorithm:
    """``name``: the ``--algo`` value. ``generators``: the ``DMPOConfig.generator`` values of the checkpoints
    it fine-tunes (empty: it trains from scratch, no checkpoint). ``build_actor(spec, **common)``: the actor
    from an :class:`~torchrl_ext.finetune.ActorSpec`. ``build_loss(cfg, actor, critic, **ppo_kwargs)``: its
    loss. ``bc_schedule``: the loss has a BC-weight schedule, advanced once per actor update
    (``loss.step_schedule()``) and logged as ``bc_coeff``."""

    name: str
    generators: tuple[str, ...]
    build_actor: Callable[..., Any] | None
    build_loss: Callable[..., Any] | None
    summary: str
    bc_schedule: bool = False


def _dmpo_actor(spec, **common):
    from .actors import DMPOActor

    actor = DMPOActor.from_pretrained(spec.checkpoint, ft_steps=spec.ft_steps, **common)
    sigma = (spec.exploration_sigma_min, spec.exploration_sigma_max)
    if sigma != (None, None):
        lo = sigma[0] if sigma[0] is not None else actor.config.exploration_sigma_min
        hi = sigma[1] if sigma[1] is not None else actor.config.exploration_sigma_max
        actor.set_exploration_bounds(lo, hi)  # Python floats, not weights: every process must set them
    return actor


def _dmpo_loss(cfg, actor, critic, **ppo_kwargs):
    from .objectives import BCSchedule, DMPOLoss

    schedule = BCSchedule(cfg.bc_schedule, initial=cfg.bc_coeff, final=cfg.bc_final,
                          num_steps=cfg.bc_decay_iters, rate=cfg.bc_rate)
    return DMPOLoss(actor, critic, bc_schedule=schedule, dispersive_coeff=cfg.dispersive_coeff,
                    entropy_coeff=cfg.entropy_coeff, **ppo_kwargs)


def _dppo_actor(spec, **common):
    from .actors import DPPOActor

    return DPPOActor.from_pretrained(spec.checkpoint, min_std=spec.dppo_min_std, ft_steps=spec.ft_steps, **common)


def _dppo_loss(cfg, actor, critic, **ppo_kwargs):
    from .objectives import DPPOLoss

    return DPPOLoss(actor, critic, entropy_coeff=cfg.entropy_coeff, **ppo_kwargs)


def _fpo_actor(spec, **common):
    from .actors import FPOActor

    return FPOActor.from_pretrained(spec.checkpoint, num_draws=spec.fpo_num_draws, **common)


def _fpo_loss(cfg, actor, critic, **ppo_kwargs):
    from .objectives import FPOLoss

    return FPOLoss(actor, critic, ratio_mode=cfg.fpo_ratio_mode, cfm_reduction=cfg.fpo_cfm_reduction, **ppo_kwargs)


ALGORITHMS: dict[str, Algorithm] = {}


def register_algorithm(algo: Algorithm) -> Algorithm:
    if algo.name in ALGORITHMS:
        raise ValueError(f"an algorithm named {algo.name!r} is already registered")
    ALGORITHMS[algo.name] = algo
    return algo


register_algorithm(Algorithm("dmpo", ("meanflow", "flow_matching"), _dmpo_actor, _dmpo_loss, bc_schedule=True,
                             summary="clipped PPO on the one-step (or K-step) chain + BC to the frozen BC policy"))
register_algorithm(Algorithm("dppo", ("diffusion",), _dppo_actor, _dppo_loss,
                             summary="DPPO: the denoising chain as an MDP (diffusion checkpoints)"))
register_algorithm(Algorithm("fpo", ("flow_matching",), _fpo_actor, _fpo_loss,
                             summary="FPO: ratio of conditional flow-matching losses (flow-matching checkpoints)"))
register_algorithm(Algorithm("gaussian", (), None, None,
                             summary="TorchRL's Gaussian PPO from scratch (ClipPPOLoss; no checkpoint)"))


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"--algo={name!r} is unknown; choose one of {tuple(ALGORITHMS)}")
    return ALGORITHMS[name]


def algorithms_for(generator: str) -> list[str]:
    """The algorithms that fine-tune checkpoints of ``generator``."""
    return [a.name for a in ALGORITHMS.values() if generator in a.generators]
