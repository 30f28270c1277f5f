"""TorchRL side of DMPO: actor, losses and environments for PPO fine-tuning of ``dmpo`` checkpoints.

* :mod:`torchrl_ext.actors`: :class:`DMPOActor` (``get_dist`` for TorchRL's PPO losses) and
  :func:`make_dmpo_critic`.
* :mod:`torchrl_ext.objectives`: :class:`DMPOLoss` (ClipPPOLoss + BC regulariser + dispersive term).
* :mod:`torchrl_ext.envs`: :func:`make_dmpo_env` (task envs in LeRobot's layout, checkpoint processors,
  chunk execution with TorchRL's ``MultiAction``).
* :mod:`torchrl_ext.finetune`: the ``dmpo-finetune`` console script.
"""

from .actors import DMPOActor, MeanFlowChainDistribution, load_dmpo_checkpoint, make_dmpo_critic
from .envs import LeRobotGymEnv, LeRobotProcessorTransform, make_dmpo_env
from .objectives import BCSchedule, DMPOLoss

__all__ = [
    "BCSchedule",
    "DMPOActor",
    "DMPOLoss",
    "LeRobotGymEnv",
    "LeRobotProcessorTransform",
    "MeanFlowChainDistribution",
    "load_dmpo_checkpoint",
    "make_dmpo_critic",
    "make_dmpo_env",
]
