"""DMPO for LeRobot: the ``dmpo`` policy type and the ``maniskill`` / ``gymnasium_robotics`` env types.

:func:`register` registers them with LeRobot's config registries, together with the ``dmpo`` processor
steps and the ``dmpo`` section of the model card LeRobot writes when it pushes a checkpoint (see
:mod:`lerobot_dmpo.hub`). LeRobot's plugin discovery runs it by importing the top-level module
``lerobot_policy_dmpo``; ``from lerobot_dmpo import DMPOConfig`` runs it too.

Importing this package itself is cheap (no torch, no LeRobot, so ``dmpo-record --help`` answers at
once): it only registers the ``lerobot_dmpo/<task>`` gymnasium ids, which LeRobot's env workers import
this package for. The names below are imported on first use (PEP 562).
"""

from __future__ import annotations

import importlib
from typing import Any

from .envs.tasks import register_gym_ids

__version__ = "0.1.0"

_EXPORTS = {"DMPOConfig": "configuration_dmpo"}
__all__ = ["DMPOConfig", "register"]


def register() -> None:
    """Register the ``dmpo`` policy config, the ``maniskill`` / ``gymnasium_robotics`` env configs and the
    processor steps with LeRobot, and add the ``dmpo`` model card section (idempotent). Imports torch and
    LeRobot's config tree; the policy network (:mod:`lerobot_dmpo.modeling_dmpo`) is imported by LeRobot's
    ``get_policy_class`` when a policy is built."""
    # --policy.type=dmpo; the processor steps (processor_dmpo also installs the model card section);
    # --env.type=maniskill / gymnasium_robotics
    from . import configuration_dmpo, processor_dmpo  # noqa: F401
    from .envs import configs  # noqa: F401


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        register()
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


register_gym_ids()  # `lerobot_dmpo/<task>`: LeRobot's gym integration imports this package to find them
