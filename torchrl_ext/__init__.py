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
* :mod:`torchrl_ext.ppo`: one PPO iteration (:func:`ppo_update`) and the held-out evaluation.
* :mod:`torchrl_ext.finetune`: the ``dmpo-finetune`` console script (``--algo=dmpo|dppo|fpo``).
"""

from .actors import ChainDistribution, DMPOActor, DPPOActor, FPOActor
from .checkpoint import load_dmpo_checkpoint, save_lerobot_checkpoint
from .critics import make_dmpo_critic
from .envs import LeRobotGymEnv, LeRobotProcessorTransform, make_dmpo_env
from .objectives import BCSchedule, DMPOLoss, DPPOLoss, FPOLoss
from .ppo import evaluate, ppo_update

__all__ = [
    "BCSchedule",
    "ChainDistribution",
    "DMPOActor",
    "DMPOLoss",
    "DPPOActor",
    "DPPOLoss",
    "FPOActor",
    "FPOLoss",
    "LeRobotGymEnv",
    "LeRobotProcessorTransform",
    "evaluate",
    "load_dmpo_checkpoint",
    "make_dmpo_critic",
    "make_dmpo_env",
    "ppo_update",
    "save_lerobot_checkpoint",
]
