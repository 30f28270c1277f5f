"""DMPO for LeRobot: the ``dmpo`` policy type and the ``maniskill`` / ``gymnasium_robotics`` env types.

Importing this package registers them with LeRobot's config registries (and adds the ``dmpo`` section
to the model card LeRobot writes when it pushes a checkpoint, see :mod:`lerobot_dmpo.hub`); LeRobot's
plugin discovery imports it through the top-level module ``lerobot_policy_dmpo``.
"""

from .configuration_dmpo import DMPOConfig
from .envs import configs as _env_configs  # noqa: F401  (registers --env.type=maniskill / gymnasium_robotics)
from .hub import install_model_card_section

install_model_card_section()  # Hub pushes of dmpo checkpoints carry the install line and the commands

__all__ = ["DMPOConfig"]
__version__ = "0.1.0"
