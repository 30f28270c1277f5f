"""Loss modules for fine-tuning ``dmpo`` checkpoints with TorchRL (all on ClipPPOLoss conventions)."""

from .chain import ChainPPOLoss
from .dmpo import BCSchedule, DMPOLoss
from .dppo import DPPOLoss
from .fpo import FPOLoss

__all__ = ["BCSchedule", "ChainPPOLoss", "DMPOLoss", "DPPOLoss", "FPOLoss"]
