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

# Held-out evaluation: ``dmpo-record --seed S`` uses env seeds ``S + i`` (i < number of episodes), PPO
# trains on ``S + iteration + j``; every evaluation (the demo, the benchmarks, ``dmpo-finetune``'s own)
# starts at ``S + HELD_OUT_SEED_OFFSET``, so no evaluated initial state was demonstrated or trained on.
HELD_OUT_SEED_OFFSET = 1_000_000


def held_out_seed(seed: int) -> int:
    """First env seed of an evaluation disjoint from a recording (and PPO run) made with ``seed``."""
    return seed + HELD_OUT_SEED_OFFSET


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


# ----------------------------------------------------------------------------- gymnasium ids
GYM_NAMESPACE = "lerobot_dmpo"
VIDEO_KEY = "video"


def gym_id(task: str) -> str:
    """Gymnasium id of a task as LeRobot's ``gym`` integration builds it: ``lerobot_dmpo/<task>``.

    The namespace is this package's import name: LeRobot imports it to register the ids when a worker
    process does not know them yet."""
    return f"{GYM_NAMESPACE}/{task}"


def make_lerobot_env(
    task: str,
    obs_type: str = "state",
    image_size: int = 64,
    render_mode: str | None = None,
    max_episode_steps: int | None = None,
    render_size: int = 256,
    video_episodes: int = 10,
    state_as_env_state: bool = False,
) -> gym.Env:
    """A task env for ``lerobot-eval`` (the entry point of every ``lerobot_dmpo/<task>`` gymnasium id).

    LeRobot 0.7 takes video frames from the observation (the first RGB image) instead of calling
    ``render()``. State-only envs therefore also return ``pixels["video"]``: the ``render_size`` frame of
    ``render()`` during the first ``video_episodes`` episodes of each sub-env (lerobot-eval writes videos of
    its first 10 episodes) and a black frame of the same size afterwards, so later episodes cost no
    rendering. With ``render_mode=None`` the frame is a 16x16 black placeholder. Image observations
    (``pixels_agent_pos``) are used as the video as they are. ``state_as_env_state`` adds
    ``environment_state``, a copy of ``agent_pos`` (LeRobot maps it to ``observation.environment_state``).
    """
    spec = get_task(task)
    env = spec.make_env(obs_type=obs_type, image_size=image_size, render_mode=render_mode,
                        max_episode_steps=max_episode_steps, render_size=render_size)
    if state_as_env_state:
        env = StateAsEnvState(env)
    if obs_type == "state":
        env = VideoFrameObservation(env, render_size if render_mode else 16, video_episodes if render_mode else 0)
    return env


class StateAsEnvState(gym.ObservationWrapper):
    """Adds ``environment_state`` = a copy of ``agent_pos`` to the observation."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        spaces = dict(env.observation_space.spaces)
        spaces["environment_state"] = spaces["agent_pos"]
        self.observation_space = gym.spaces.Dict(spaces)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        return {**observation, "environment_state": np.array(observation["agent_pos"], copy=True)}


class VideoFrameObservation(gym.ObservationWrapper):
    """Adds ``pixels = {"video": uint8 (size, size, 3)}`` to a state observation (see :func:`make_lerobot_env`)."""

    def __init__(self, env: gym.Env, size: int, rendered_episodes: int):
        super().__init__(env)
        self.size, self.rendered_episodes, self.episodes = int(size), int(rendered_episodes), 0
        frame = gym.spaces.Box(0, 255, (self.size, self.size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(
            {**env.observation_space.spaces, "pixels": gym.spaces.Dict({VIDEO_KEY: frame})}
        )

    def reset(self, **kwargs):
        self.episodes += 1
        return super().reset(**kwargs)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.episodes <= self.rendered_episodes:
            frame = np.asarray(self.env.render(), dtype=np.uint8)
            if frame.shape != (self.size, self.size, 3):
                raise RuntimeError(f"render() gave a frame of shape {frame.shape}, expected {(self.size, self.size, 3)}")
        else:
            frame = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        return {**observation, "pixels": {VIDEO_KEY: frame}}


def register_gym_ids() -> None:
    """Register ``lerobot_dmpo/<task>`` for every task (idempotent)."""
    for name in list_tasks():
        if gym_id(name) not in gym.registry:
            gym.register(gym_id(name), entry_point=make_lerobot_env, kwargs={"task": name},
                         disable_env_checker=True)
