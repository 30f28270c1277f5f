"""Entry point found by LeRobot's plugin discovery (distributions named ``lerobot_policy_*``)."""

import lerobot_dmpo

# the ``dmpo`` policy type, the ``maniskill`` / ``gymnasium_robotics`` env types, the processor steps and the
# model card section; the policy network is imported by LeRobot's ``get_policy_class`` when it builds one
lerobot_dmpo.register()
