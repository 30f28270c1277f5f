"""TorchRL side of DMPO: fine-tuning ``dmpo`` LeRobot checkpoints with PPO, along the flow

checkpoint -> actor -> loss -> checkpoint:

* :mod:`torchrl_ext.checkpoint`: load a LeRobot checkpoint (policy + processors), save the fine-tuned one,
  resumable training state (read with ``weights_only=True``).
* :mod:`torchrl_ext.envs`: :func:`make_dmpo_env` (task envs in LeRobot's layout, checkpoint processors,
  chunk execution with TorchRL's ``MultiAction``).
* :mod:`torchrl_ext.actors`: :class:`DMPOActor`, :class:`DPPOActor` (stochastic sampling chains with
  ``get_dist`` for TorchRL's PPO losses), :class:`FPOActor`, TorchRL's Gaussian actor for the baseline.
* :mod:`torchrl_ext.critics`: :func:`make_dmpo_critic`.
* :mod:`torchrl_ext.objectives`: :class:`DMPOLoss` (ClipPPOLoss + BC regulariser + dispersive term),
  :class:`DPPOLoss`, :class:`FPOLoss`.
* :mod:`torchrl_ext.algos`: the fine-tuning algorithms, one registry entry each (checkpoints, actor, loss).
* :mod:`torchrl_ext.ppo`: one PPO iteration (:func:`ppo_update`).
* :mod:`torchrl_ext.training`: the run machinery every trainer shares (run folder, resume, metrics,
  checkpoints, held-out :func:`evaluate`, curves, the command line).
* :mod:`torchrl_ext.finetune`: ``dmpo-finetune`` (PPO: ``--algo=dmpo|dppo|fpo|gaussian``).
* :mod:`torchrl_ext.qlearn`: ``dmpo-qlearn`` (MeanFlow Q-learning, or TorchRL's ``FQLLoss``, offline then online).

Names are imported on first use (PEP 562), so the console scripts start without loading torch for ``--help``.
"""

from __future__ import annotations

from .training.cli import lazy_exports

_EXPORTS = {
    "ALGORITHMS": "algos", "Algorithm": "algos", "register_algorithm": "algos",
    "ChainDistribution": "actors", "DMPOActor": "actors", "DPPOActor": "actors", "FPOActor": "actors",
    "SampledNoisePolicy": "actors",
    "load_dmpo_checkpoint": "checkpoint", "save_lerobot_checkpoint": "checkpoint",
    "make_dmpo_critic": "critics",
    "LeRobotGymEnv": "envs", "LeRobotProcessorTransform": "envs", "make_dmpo_env": "envs",
    "BCSchedule": "objectives", "BestOfKActor": "objectives", "DMPOLoss": "objectives", "DPPOLoss": "objectives",
    "FPOLoss": "objectives", "MeanFlowQLoss": "objectives", "make_dmpo_qvalue": "objectives",
    "ppo_update": "ppo",
    "RunDir": "training", "evaluate": "training",
}
__all__ = sorted(_EXPORTS)


__getattr__ = lazy_exports(__name__, _EXPORTS)


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
