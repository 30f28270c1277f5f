"""gymnasium-robotics Fetch tasks (MuJoCo) with multimodal scripted experts.

Registered tasks (suite ``"gymnasium_robotics"``):

* ``FetchPickAndPlace-v4`` (main task): pick the block and bring it to the goal, which is on
  the table or (half of the episodes) up to 45 cm in the air. state_dim 28, action_dim 4.
* ``FetchReach-v4`` (fast smoke task): bring the gripper to a goal point. state_dim 13.

Env conventions (see :mod:`lerobot_dmpo.envs.tasks`):

* ``agent_pos`` = ``concat(observation, desired_goal)`` of the goal-env dict, float32. For
  PickAndPlace: grip pos (0:3), object pos (3:6), object - grip (6:9), finger joints (9:11),
  object rot (11:14), object velp (14:17), object velr (17:20), grip velp (20:23),
  finger vel (23:25), goal (25:28).
* ``pixels`` (``obs_type="pixels_agent_pos"``): ``{"front": uint8 (S, S, 3)}`` from a fixed
  free camera looking at the table from the side opposite the robot (the red goal marker is
  visible), rendered offscreen with MuJoCo. ``MUJOCO_GL`` defaults to ``egl`` (works headless
  with Mesa's ``libegl-mesa0`` + ``libgl1-mesa-dri``); ``osmesa`` needs ``libosmesa6``.
* action: ``[dx, dy, dz, gripper]`` in ``[-1, 1]`` (x 5 cm per step of the mocap target;
  gripper > 0 opens, < 0 closes). Actions are validated (shape, NaN) and clipped.
* reward: ``reward_type="sparse"`` (default) gives 1.0 on the success step, else 0.0;
  ``"dense"`` gives ``-distance(achieved_goal, desired_goal)``.
* ``info["is_success"]`` is the env's own ``distance < 5 cm`` test at this step. Episodes
  **terminate on the first success step** (no holding period, as in the other suites: the
  expert would hold the block at the goal anyway, and success rates stay comparable);
  truncation at ``max_episode_steps`` (default: Fetch's stock 50; the PickAndPlace expert
  needs 18-25 steps on average and at most ~35 on 400 seeded episodes).

Expert strategies, ``FetchPickAndPlace-v4`` (:class:`FetchPickAndPlaceExpert`): two binary
choices drawn per episode give four strategies ``{top,side}_{lift,low}``:

* approach ``top``: hover a few cm above the block, descend vertically, close.
  approach ``side``: go to a via-point 8-11 cm beside the block along x (on the side facing the
  gripper), descend to table height *beside* the block, then slide in horizontally, close.
  An average of the two descends onto the block's edge.
* carry ``lift``: raise the block to ``max(goal z, table + 12-18 cm)``, move horizontally
  above the goal, then go down (or straight) to the goal: an upside-down L.
  carry ``low``: raise the block only 2-4 cm, move horizontally just above the table, then
  rise vertically to the goal (air goals): an L the other way round.

Per-episode jitter (hover height, side offset, carry heights) makes two episodes of the same
strategy differ a little; the choice between strategies makes them differ a lot. If the block
slips out during the carry, the expert re-opens and re-grasps (same approach).

``FetchReach-v4`` (:class:`FetchReachExpert`): ``direct`` (straight line to the goal) or
``arc`` (via a point 10-15 cm above the midpoint, then down to the goal).
"""

from __future__ import annotations

import atexit
import functools
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .tasks import OBS_TYPES, ScriptedExpert, TaskSpec, register_task

FETCH_FPS = 25  # dt = 20 substeps x 2 ms
CAMERA_NAME = "front"
# Free camera on the far side of the table, looking back towards the robot.
FRONT_CAMERA = {"lookat": (1.3, 0.75, 0.6), "distance": 1.1, "azimuth": 180.0, "elevation": -30.0}
_RENDER_INSTALL_HINT = (
    "Offscreen MuJoCo rendering needs an OpenGL backend. On headless Linux use EGL "
    "(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri; MUJOCO_GL=egl, the default here) "
    "or OSMesa (apt-get install libosmesa6; MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa)."
)

# (gym id, stock observation size, description)
_FETCH_TASKS = {
    "FetchPickAndPlace-v4": (
        25,
        "Pick up the block and place it at the red goal (on the table or in the air).",
    ),
    "FetchReach-v4": (10, "Move the gripper to the red goal point."),
}
_SPECS_DEFAULT_STEPS = {"FetchPickAndPlace-v4": 50, "FetchReach-v4": 50}
# MjData fields that fix what a frame shows (the rest is derived by mj_forward)
_RENDER_STATE = ("qpos", "qvel", "act", "mocap_pos", "mocap_quat")


def _check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(action, dtype=np.float32)
    if a.shape != shape:
        a_flat = a.reshape(-1) if a.size == int(np.prod(shape)) else None
        if a_flat is None or a.ndim > 2 or (a.ndim == 2 and a.shape[0] != 1):
            raise ValueError(f"action has shape {a.shape}, expected {shape} (values in [-1, 1])")
        a = a_flat
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


class FetchEnv(gym.Env):
    """One Fetch task from gymnasium-robotics, in the package's LeRobot-style conventions.

    Args:
        task: gymnasium id, one of ``FetchPickAndPlace-v4``, ``FetchReach-v4``.
        obs_type: ``"state"`` or ``"pixels_agent_pos"``.
        image_size: side of the square ``pixels`` images.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns ``render_size`` RGB).
        max_episode_steps: time limit (default: the task's default, see module docstring).
        reward_type: ``"sparse"`` (1 on success) or ``"dense"`` (minus goal distance).
        render_size: side of ``render()`` frames (videos); default ``max(image_size, 256)``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FETCH_FPS}

    def __init__(
        self,
        task: str = "FetchPickAndPlace-v4",
        obs_type: str = "state",
        image_size: int = 64,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        reward_type: str = "sparse",
        render_size: int | None = None,
    ):
        if task not in _FETCH_TASKS:
            raise ValueError(f"unknown Fetch task {task!r}; known: {sorted(_FETCH_TASKS)}")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type {obs_type!r} is unknown; choose one of {OBS_TYPES}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is unsupported; use None or 'rgb_array'")
        if reward_type not in ("sparse", "dense"):
            raise ValueError(f"reward_type {reward_type!r} is unknown; use 'sparse' or 'dense'")
        if int(image_size) <= 0:
            raise ValueError(f"image_size must be positive, got {image_size}")
        import gymnasium_robotics  # noqa: PLC0415  (heavy: mujoco)

        gym.register_envs(gymnasium_robotics)
        self.task = task
        self.obs_type = obs_type
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.render_size = int(render_size or max(self.image_size, 256))
        self.reward_type = reward_type
        self._max_episode_steps = int(max_episode_steps or _SPECS_DEFAULT_STEPS[task])
        self.task_description = _FETCH_TASKS[task][1]
        # Raw MuJoCo env (no TimeLimit / checker wrappers): we own truncation and validation.
        self._env = gym.make(task).unwrapped
        model = self._env.model
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.render_size, self.image_size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.render_size, self.image_size)
        # Hide the mocap body's debug cross-hair (long translucent green lines) in images.
        mocap_body = model.body("robot0:mocap").id
        model.geom_rgba[model.geom_bodyid == mocap_body, 3] = 0.0
        self.state_dim = _FETCH_TASKS[task][0] + 3
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        obs_spaces: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (self.state_dim,), dtype=np.float32)
        }
        if obs_type == "pixels_agent_pos":
            s = self.image_size
            obs_spaces["pixels"] = spaces.Dict({CAMERA_NAME: spaces.Box(0, 255, (s, s, 3), dtype=np.uint8)})
        self.observation_space = spaces.Dict(obs_spaces)
        self._viewers: dict[int, Any] = {}  # one offscreen viewer (GL context) per image size
        self._render_data: Any = None  # what the viewers draw: a copy of the state, made at the first frame (_render)
        self._free_at_exit: Any = None
        self._goal_obs: dict[str, np.ndarray] | None = None
        self._elapsed = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        goal_obs, _ = self._env.reset(seed=seed)
        self._goal_obs = goal_obs
        self._elapsed = 0
        success = bool(self._env._is_success(goal_obs["achieved_goal"], goal_obs["desired_goal"]))
        return self._obs(goal_obs), {"is_success": success}

    def step(self, action):
        if self._goal_obs is None:
            raise RuntimeError("call reset() before step()")
        a = _check_action(action, self.action_space.shape)
        goal_obs, _, _, _, info = self._env.step(a)
        self._goal_obs = goal_obs
        self._elapsed += 1
        success = bool(info["is_success"])
        if self.reward_type == "sparse":
            reward = float(success)
        else:
            reward = -float(np.linalg.norm(goal_obs["achieved_goal"] - goal_obs["desired_goal"]))
        terminated = success
        truncated = (not terminated) and self._elapsed >= self._max_episode_steps
        return self._obs(goal_obs), reward, terminated, truncated, {"is_success": success}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._render(self.render_size)

    def close(self):
        if self._free_at_exit is not None:
            self._free_at_exit()
            atexit.unregister(self._free_at_exit)
            self._free_at_exit = None
        self._env.close()

    # ------------------------------------------------------------------ helpers
    def _obs(self, goal_obs: dict[str, np.ndarray]) -> dict[str, Any]:
        state = np.concatenate([goal_obs["observation"], goal_obs["desired_goal"]]).astype(np.float32)
        obs: dict[str, Any] = {"agent_pos": state}
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = {CAMERA_NAME: self._render(self.image_size)}
        return obs

    def _render(self, size: int) -> np.ndarray:
        import mujoco  # noqa: PLC0415  (loaded with gymnasium_robotics already)

        if self._render_data is None:
            self._render_data = mujoco.MjData(self._env.model)
        viewer = self._viewers.get(size)
        if viewer is None:
            viewer = self._viewers[size] = self._make_viewer(size)
        viewer.make_context_current()
        # Render a copy of the simulation state, never the live one: Fetch's render callback (which moves the
        # goal marker) runs mj_forward, and that refreshes the body positions the next step's mocap control
        # reads, so rendering the live data would change the physics (by millimetres within an episode) and
        # an env with a camera, or one recording video, would not behave like the state-only env.
        live, scratch = self._env.data, self._render_data
        for name in _RENDER_STATE:
            getattr(scratch, name)[:] = getattr(live, name)
        scratch.time = live.time
        mujoco.mj_forward(self._env.model, scratch)  # the marker offset below reads site positions
        self._env.data = scratch
        try:
            self._env._render_callback()  # moves the goal marker site to the current goal
        finally:
            self._env.data = live
        return np.ascontiguousarray(viewer.render("rgb_array"))

    def _make_viewer(self, size: int):
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer  # noqa: PLC0415

            viewer = OffScreenViewer(self._env.model, self._render_data, size, size)
        except Exception as e:  # noqa: BLE001  (backend failures come as many exception types)
            raise RuntimeError(
                f"could not create a MuJoCo offscreen context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                f"{type(e).__name__}: {e}. {_RENDER_INSTALL_HINT}"
            ) from e
        if self._free_at_exit is None:
            # Free GL contexts before EGL's own atexit eglTerminate (atexit is LIFO), otherwise
            # interpreter shutdown prints "Exception ignored in OffScreenViewer.__del__".
            self._free_at_exit = functools.partial(_free_viewers, self._viewers)
            atexit.register(self._free_at_exit)
        cam = viewer.cam
        cam.lookat[:] = FRONT_CAMERA["lookat"]
        cam.distance = FRONT_CAMERA["distance"]
        cam.azimuth = FRONT_CAMERA["azimuth"]
        cam.elevation = FRONT_CAMERA["elevation"]
        return viewer


def _free_viewers(viewers: dict[int, Any]) -> None:
    for v in viewers.values():
        try:
            v.free()
        except Exception:  # noqa: BLE001, S110  (context already gone)
            pass
    viewers.clear()


# ---------------------------------------------------------------------- experts
def _move(target: np.ndarray, grip: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Position part of the action that puts the mocap target at ``target`` (5 cm per unit)."""
    return np.clip(gain * (target - grip) / 0.05, -1.0, 1.0)


class FetchPickAndPlaceExpert(ScriptedExpert):
    """Four strategies ``{top,side}_{lift,low}``: see the module docstring."""

    strategies = ("top_lift", "top_low", "side_lift", "side_low")

    def _on_reset(self, env: gym.Env) -> None:
        self.approach, self.carry = self.strategy.split("_")
        rng = self.rng
        self.hover = float(rng.uniform(0.05, 0.08))  # height of the first via-point above the block
        self.side_offset = float(rng.uniform(0.08, 0.11))
        self.lift_height = float(rng.uniform(0.12, 0.18))  # "lift": carry height above the table block
        self.low_height = float(rng.uniform(0.02, 0.04))  # "low": carry height above the table block
        self.phase = "init"
        self.waypoint = 0
        self.close_steps = 0

    def act(self, env: gym.Env, obs: dict[str, Any]) -> np.ndarray:
        s = np.asarray(obs["agent_pos"], dtype=np.float64)
        grip, obj, fingers, goal = s[0:3], s[3:6], s[9:11], s[25:28]
        if self.phase == "init":
            self.table_z = float(obj[2])  # block centre height when resting on the table
            self.side_sign = 1.0 if grip[0] >= obj[0] else -1.0
            self.phase = "approach"
        grasp = np.array([obj[0], obj[1], obj[2] - 0.005])

        if self.phase == "carry" and np.linalg.norm(obj - grip) > 0.04:  # dropped it: re-grasp
            self.phase, self.waypoint = "approach", 0
        if self.phase == "approach":
            if self.approach == "top":
                via = [obj + (0.0, 0.0, self.hover)]
            else:
                side = obj + (self.side_sign * self.side_offset, 0.0, 0.0)
                via = [side + (0.0, 0.0, self.hover), np.array([side[0], side[1], grasp[2]])]
            tol = (0.02, 0.012)
            while self.waypoint < len(via) and np.linalg.norm(via[self.waypoint] - grip) < tol[self.waypoint]:
                self.waypoint += 1
            if self.waypoint < len(via):
                return self._action(_move(via[self.waypoint], grip, 1.2), 1.0)
            open_ = fingers.sum() > 0.085  # fingers fully open (matters after a failed grasp)
            if open_ and np.linalg.norm((grasp - grip)[:2]) < 0.008 and abs(grasp[2] - grip[2]) < 0.012:
                self.phase, self.close_steps = "close", 0
            else:
                return self._action(_move(grasp, grip, 1.0), 1.0)
        if self.phase == "close":
            self.close_steps += 1
            if self.close_steps >= 3 and fingers.sum() < 0.06:
                self.phase, self.waypoint = "carry", 0
                self.carry_z = self.table_z + (self.lift_height if self.carry == "lift" else self.low_height)
                if self.carry == "lift":
                    self.carry_z = max(self.carry_z, float(goal[2]))
                self.carry_xy = grip[:2].copy()
            return self._action(_move(grasp, grip), -1.0)
        # carry: grip targets chosen so that the held block lands on the goal
        g = goal - (obj - grip)
        via = [
            np.array([self.carry_xy[0], self.carry_xy[1], self.carry_z]),  # vertical leg
            np.array([g[0], g[1], self.carry_z]),  # horizontal leg
        ]
        while self.waypoint < len(via) and np.linalg.norm(via[self.waypoint] - grip) < 0.025:
            self.waypoint += 1
        target = via[self.waypoint] if self.waypoint < len(via) else g
        return self._action(_move(target, grip, 1.2), -1.0)

    @staticmethod
    def _action(xyz: np.ndarray, gripper: float) -> np.ndarray:
        return np.concatenate([xyz, [gripper]]).astype(np.float32)


class FetchReachExpert(ScriptedExpert):
    """``direct`` straight line, or ``arc`` through a via-point 10-15 cm above the midpoint."""

    strategies = ("direct", "arc")

    def _on_reset(self, env: gym.Env) -> None:
        self.arc_height = float(self.rng.uniform(0.10, 0.15))
        self.via: np.ndarray | None = None
        self.via_done = self.strategy == "direct"

    def act(self, env: gym.Env, obs: dict[str, Any]) -> np.ndarray:
        s = np.asarray(obs["agent_pos"], dtype=np.float64)
        grip, goal = s[0:3], s[10:13]
        if self.via is None:
            self.via = (grip + goal) / 2 + (0.0, 0.0, self.arc_height)
        if not self.via_done and np.linalg.norm(self.via - grip) < 0.03:
            self.via_done = True
        target = goal if self.via_done else self.via
        return np.concatenate([_move(target, grip, 1.2), [0.0]]).astype(np.float32)


# ---------------------------------------------------------------------- registry
def make_fetch_env(
    task: str,
    obs_type: str = "state",
    image_size: int = 64,
    render_mode: str | None = None,
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> FetchEnv:
    """``TaskSpec.make_env`` of the Fetch tasks (``functools.partial(make_fetch_env, task)``, picklable)."""
    return FetchEnv(task, obs_type, image_size, render_mode, max_episode_steps, **kwargs)


PICK_AND_PLACE = register_task(
    TaskSpec(
        name="FetchPickAndPlace-v4",
        suite="gymnasium_robotics",
        description=_FETCH_TASKS["FetchPickAndPlace-v4"][1],
        max_episode_steps=_SPECS_DEFAULT_STEPS["FetchPickAndPlace-v4"],
        fps=FETCH_FPS,
        state_dim=28,
        action_dim=4,
        cameras=(CAMERA_NAME,),
        make_env=functools.partial(make_fetch_env, "FetchPickAndPlace-v4"),
        make_expert=FetchPickAndPlaceExpert,
    )
)
REACH = register_task(
    TaskSpec(
        name="FetchReach-v4",
        suite="gymnasium_robotics",
        description=_FETCH_TASKS["FetchReach-v4"][1],
        max_episode_steps=_SPECS_DEFAULT_STEPS["FetchReach-v4"],
        fps=FETCH_FPS,
        state_dim=13,
        action_dim=4,
        cameras=(CAMERA_NAME,),
        make_env=functools.partial(make_fetch_env, "FetchReach-v4"),
        make_expert=FetchReachExpert,
    )
)
