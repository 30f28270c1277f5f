"""Entry point found by LeRobot's plugin discovery (distributions named ``lerobot_policy_*``)."""

import lerobot_dmpo  # noqa: F401  (registers the ``dmpo`` policy and the env types)
