"""Loss modules for fine-tuning ``dmpo`` checkpoints with TorchRL: PPO losses on ClipPPOLoss conventions
(DMPO, DPPO, FPO) and MeanFlow Q-learning on LossModule / SAC-style conventions."""

from .chain import ChainPPOLoss
from .dmpo import BCSchedule, DMPOLoss
from .dppo import DPPOLoss
from .fpo import FPOLoss
from .meanflow_q import BestOfKActor, MeanFlowQLoss, export_critics, import_critics, make_dmpo_qvalue

__all__ = ["BCSchedule", "BestOfKActor", "ChainPPOLoss", "DMPOLoss", "DPPOLoss", "FPOLoss", "MeanFlowQLoss",
           "export_critics", "import_critics", "make_dmpo_qvalue"]
