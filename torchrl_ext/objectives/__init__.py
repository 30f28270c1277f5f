"""Loss modules for fine-tuning ``dmpo`` policies with TorchRL."""

from .dmpo import BCSchedule, DMPOLoss

__all__ = ["BCSchedule", "DMPOLoss"]
