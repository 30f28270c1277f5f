"""Registry of simulated tasks: one place that says how to build an env and its scripted expert.

Every task env is a single (non-vectorised) ``gymnasium.Env`` that speaks LeRobot's gym
conventions, so the same env serves ``dmpo-record``, ``lerobot-eval`` (through the plugin's
``EnvConfig``\\ s) and TorchRL (through ``torchrl_ext.envs``):

* observation: ``{"agent_pos": float32 (state_dim,)}`` plus, when ``obs_type="pixels_agent_pos"``,
  ``{"pixels": {camera: uint8 (H, W, 3)}}``. LeRobot's ``preprocess_observation`` maps these to
  ``observation.state`` and ``observation.images.<camera>``; ``dmpo-record`` writes the same keys.
* action: float32 ``(action_dim,)`` in ``[-1, 1]``.
* ``info["is_success"]``: bool, success *at this step* (episodes terminate on success).
* attributes ``_max_episode_steps`` (int) and ``task_description`` (str), as ``lerobot-eval`` reads.

Simulator imports happen inside ``make_env`` so importing this module is cheap.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

OBS_TYPES = ("state", "pixels_agent_pos")


class ScriptedExpert(abc.ABC):
    """A hand-written controller with several distinct strategies (no learned weights).

    ``reset`` is called after every ``env.reset`` and picks a strategy (uniformly at random from
    ``rng`` unless one is forced); ``act`` maps the current observation (and, where needed, the
    privileged simulator state read from ``env.unwrapped``) to an action in ``[-1, 1]``.
    """

    strategies: tuple[str, ...] = ()

    def reset(self, env: gym.Env, rng: np.random.Generator, strategy: str | None = None) -> str:
        if strategy is None:
            strategy = self.strategies[int(rng.integers(len(self.strategies)))]
        if strategy not in self.strategies:
            raise ValueError(f"strategy {strategy!r} is unknown; choose one of {self.strategies}")
        self.strategy = strategy
        self.rng = rng
        self._on_reset(env)
        return strategy

    def _on_reset(self, env: gym.Env) -> None:  # noqa: B027  (optional hook)
        """Per-episode set-up after the strategy is chosen (e.g. sample a via-point)."""

    @abc.abstractmethod
    def act(self, env: gym.Env, obs: dict[str, Any]) -> np.ndarray:
        """Action ``(action_dim,)`` float32 in ``[-1, 1]``."""


@dataclass(frozen=True)
class TaskSpec:
    """What the rest of the package needs to know about one task.

    Args:
        name: the task id users pass (``--env.task``, ``dmpo-record --task``), e.g. ``"PickCube-v1"``.
        suite: ``"maniskill"`` or ``"gymnasium_robotics"`` (also the LeRobot ``--env.type``).
        description: natural-language task string stored in datasets and given to policies.
        max_episode_steps: time limit of one episode.
        fps: control frequency, stored in the dataset.
        state_dim / action_dim: sizes of ``agent_pos`` and of the action.
        cameras: camera names available with ``obs_type="pixels_agent_pos"`` (empty: none).
        make_env: ``make_env(obs_type="state", image_size=64, render_mode=None, max_episode_steps=None)``
            returns a fresh env following the module conventions.
        make_expert: returns a new :class:`ScriptedExpert` for this task.
    """

    name: str
    suite: str
    description: str
    max_episode_steps: int
    fps: int
    state_dim: int
    action_dim: int
    cameras: tuple[str, ...]
    make_env: Callable[..., gym.Env]
    make_expert: Callable[[], ScriptedExpert]


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    if spec.name in TASKS:
        raise ValueError(f"task {spec.name!r} is registered twice")
    TASKS[spec.name] = spec
    return spec


def get_task(name: str, suite: str | None = None) -> TaskSpec:
    """Look a task up by name; the error lists the known ones (per suite if ``suite`` is given)."""
    _load_suites()
    spec = TASKS.get(name)
    if spec is None or (suite is not None and spec.suite != suite):
        known = sorted(n for n, s in TASKS.items() if suite is None or s.suite == suite)
        where = f" in suite {suite!r}" if suite else ""
        raise ValueError(f"unknown task {name!r}{where}; known tasks: {', '.join(known)}")
    return spec


def list_tasks(suite: str | None = None) -> list[str]:
    _load_suites()
    return sorted(n for n, s in TASKS.items() if suite is None or s.suite == suite)


def _load_suites() -> None:
    # Importing the suite modules registers their tasks (they import simulators lazily).
    from . import gym_robotics, maniskill  # noqa: F401
