"""Start-up cost: what importing the package and ``dmpo-record --help`` load, checked in fresh interpreters.

Behaviour, not timing: the heavy dependencies (torch, torchvision, LeRobot, TorchRL, the simulators,
matplotlib) are imported where they are used, so ``import lerobot_dmpo`` and ``dmpo-record --help`` answer
without them, and LeRobot's plugin import registers everything without the policy network or TorchRL.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import TEST_ENV, VENV_BIN

# none of these loads for `import lerobot_dmpo` (the gymnasium ids) or `dmpo-record --help`
HEAVY = ("torch", "torchvision", "lerobot", "diffusers", "torchrl", "tensordict", "matplotlib", "mani_skill",
         "sapien", "mujoco", "gymnasium_robotics", "datasets")
# LeRobot's config tree needs torch and torchvision, but the plugin import needs none of these
NOT_FOR_REGISTRATION = ("lerobot_dmpo.modeling_dmpo", "torchrl", "tensordict", "matplotlib", "mani_skill",
                        "sapien", "mujoco", "gymnasium_robotics")


def _python(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_package_import_is_light_and_the_plugin_import_registers_everything_lazily():
    got = _python(f"""
import json, sys
import lerobot_dmpo
import gymnasium as gym
light = {{"heavy": sorted(m for m in {HEAVY!r} if m in sys.modules),
          "gym_ids": sorted(k for k in gym.registry if k.startswith("lerobot_dmpo/"))}}
import lerobot_policy_dmpo  # what LeRobot's plugin discovery imports
from lerobot.common import train_utils
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ProcessorStepRegistry
loaded = sorted(m for m in {NOT_FOR_REGISTRATION!r} if m in sys.modules)
from lerobot.policies.factory import get_policy_class  # LeRobot's naming convention: modeling_dmpo.DMPOPolicy
policy_cls = get_policy_class("dmpo")
print(json.dumps({{**light, "loaded": loaded, "policy": policy_cls.__module__ + "." + policy_cls.__name__,
    "dmpo": "dmpo" in PreTrainedConfig.get_known_choices(),
    "envs": sorted({{"maniskill", "gymnasium_robotics"}} & set(EnvConfig.get_known_choices())),
    "step": "dmpo_input_check" in ProcessorStepRegistry.list(),
    "card": bool(getattr(train_utils.generate_model_card, "_dmpo_section", False)),
    "config": lerobot_dmpo.DMPOConfig is PreTrainedConfig.get_choice_class("dmpo")}}))
""")
    assert got["heavy"] == [], f"`import lerobot_dmpo` loads {got['heavy']}"
    assert "lerobot_dmpo/PickCube-v1" in got["gym_ids"] and "lerobot_dmpo/FetchPickAndPlace-v4" in got["gym_ids"]
    assert got["loaded"] == [], f"`import lerobot_policy_dmpo` loads {got['loaded']}"
    assert got["dmpo"] and got["envs"] == ["gymnasium_robotics", "maniskill"] and got["step"] and got["card"]
    assert got["config"] and got["policy"] == "lerobot_dmpo.modeling_dmpo.DMPOPolicy"


@pytest.mark.parametrize(("prog", "options"), [("dmpo-record", ("--task", "--list_tasks")),
                                              ("dmpo-finetune", ("--checkpoint", "--output_dir")),
                                              ("dmpo-qlearn", ("--checkpoint", "--output_dir"))])
def test_cli_help_loads_no_heavy_module(prog, options):
    out = subprocess.run([sys.executable, "-X", "importtime", str(VENV_BIN / prog), "--help"],
                         env=TEST_ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert all(o in out.stdout for o in options)
    imported = {line.rsplit("|", 1)[1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    loaded = sorted(m for m in imported if m.split(".")[0] in HEAVY)
    assert loaded == [], f"`{prog} --help` imports {loaded[:20]}"
