"""ManiSkill3 tasks (CPU simulation) behind the conventions of :mod:`lerobot_dmpo.envs.tasks`.

Registered tasks (suite ``"maniskill"``), all on the Panda arm, simulated with
``sim_backend="physx_cpu"``, ``num_envs=1``, 20 Hz control:

=======================  ====================  ======  =====  =========  ==============================
task                     controller            action  state  max steps  cameras
=======================  ====================  ======  =====  =========  ==============================
``PickCube-v1``          ``pd_ee_delta_pos``   4       42     100        ``base_camera``
``StackCube-v1``         ``pd_ee_delta_pos``   4       48     100        ``base_camera``, ``hand_camera``
``PegInsertionSide-v1``  ``pd_ee_delta_pose``  7       43     150        ``base_camera``, ``hand_camera``
=======================  ====================  ======  =====  =========  ==============================

(The scripted experts need at most 60 / 70 / 115 steps; ManiSkill's own limits are 50 / 50 / 100.)

Actions are normalised to ``[-1, 1]``: ``pd_ee_delta_pos`` is ``(dx, dy, dz, gripper)`` with one unit
= 0.1 m of end-effector displacement in the robot base frame (world-aligned here) and gripper
``+1`` open / ``-1`` closed; ``pd_ee_delta_pose`` adds ``(drx, dry, drz)`` before the gripper, an
XYZ-Euler rotation increment in the base frame, 0.1 rad per unit (its norm is clipped to 1).
Note the sign: ManiSkill 3.0.1 scales it by ``rot_lower = -0.1``, so ``+1`` turns by **-0.1 rad**;
the wrapper passes actions through unchanged, so data stays compatible with plain ManiSkill.
PegInsertionSide needs the rotation: the peg lies at a random yaw of +-60 degrees from the hole
axis (+-22.5 degrees) and the hole leaves 3 mm of clearance.

``agent_pos`` is ManiSkill's flattened ``"state"`` observation (proprioception ``qpos``, ``qvel``
and the task extras: TCP pose, object poses, goal, relative vectors), identical in both obs types.
Images come from ManiSkill's sensor cameras, re-sized by setting the sensor width/height (so the
camera renders at ``image_size`` directly, no resampling).

The wrapper (:class:`ManiSkillEnv`) un-batches ManiSkill's torch tensors into numpy, validates and
clips actions, terminates on success and truncates at ``max_episode_steps`` (its own counter;
ManiSkill's time limit is disabled). ``reset(seed=s)`` makes an episode fully reproducible, and
ManiSkill's internal re-seeding of the global torch RNG is isolated so it does not touch the
caller's torch random state (a policy sampling noise after ``env.reset`` stays independent).

Rewards are ManiSkill's ``normalized_dense`` (in ``[0, 1]``; 1 on success) unless ``reward_mode`` is
given. Scripted experts: see :mod:`lerobot_dmpo.envs.maniskill_experts`.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np

from .tasks import OBS_TYPES, TaskSpec, register_task

CONTROL_FREQ = 20  # Hz, ManiSkill's default for these tasks (sim at 100 Hz)

# name -> (control_mode, state_dim, cameras, max_episode_steps, description)
_TASKS: dict[str, tuple[str, int, tuple[str, ...], int, str]] = {
    "PickCube-v1": (
        "pd_ee_delta_pos",
        42,
        ("base_camera",),
        100,
        "Pick up the red cube and move it to the green goal position.",
    ),
    "StackCube-v1": (
        "pd_ee_delta_pos",
        48,
        ("base_camera", "hand_camera"),
        100,
        "Pick up the red cube and stack it on top of the green cube, then let go.",
    ),
    "PegInsertionSide-v1": (
        "pd_ee_delta_pose",
        43,
        ("base_camera", "hand_camera"),
        150,
        "Pick up the peg and insert its orange end into the hole in the box.",
    ),
}
_ACTION_DIM = {"pd_ee_delta_pos": 4, "pd_ee_delta_pose": 7}


def _np(x: Any) -> np.ndarray:
    """First (only) env of a batched torch tensor, as numpy."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim >= 1 and x.shape[0] == 1 else x


def reset_state_without_contacts(ms_env) -> tuple[Any, dict]:
    """``(obs, info)`` of a just-reset CPU ManiSkill env, evaluated without contacts.

    The CPU scene keeps the previous episode's contacts until the next physics step, so contact-based
    flags (PickCube's ``is_grasped`` in ``agent_pos``) would read "grasped" in the first observation
    after a successful episode; the reset state is re-evaluated with the contact query returning zeros."""
    import torch

    scene = ms_env.scene
    scene.get_pairwise_contact_impulses = lambda *_: torch.zeros((1, 3))
    try:
        info = ms_env.get_info()
        return ms_env.get_obs(info), info
    finally:
        del scene.get_pairwise_contact_impulses


class ManiSkillEnv(gym.Env):
    """One ManiSkill3 env (``num_envs=1``, CPU physics) as a plain LeRobot-style ``gymnasium.Env``.

    Args:
        task: ManiSkill env id, one of :data:`_TASKS`.
        obs_type: ``"state"`` or ``"pixels_agent_pos"``.
        image_size: side of the square camera images (``pixels_agent_pos`` only).
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` then returns ``uint8 (S, S, 3)``).
        max_episode_steps: time limit; default per task (see module docstring).
        render_size: side of the ``render()`` image (ManiSkill's human render camera).
        reward_mode: ManiSkill reward mode (``"normalized_dense"``, ``"dense"``, ``"sparse"``).
        cameras: subset of the task's cameras to return (default: all of them).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}

    def __init__(
        self,
        task: str,
        obs_type: str = "state",
        image_size: int = 64,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        render_size: int = 256,
        reward_mode: str = "normalized_dense",
        cameras: tuple[str, ...] | None = None,
    ):
        if task not in _TASKS:
            raise ValueError(f"unknown ManiSkill task {task!r}; known: {', '.join(sorted(_TASKS))}")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        control_mode, state_dim, all_cams, default_steps, description = _TASKS[task]
        cams = tuple(all_cams if cameras is None else cameras)
        if unknown := set(cams) - set(all_cams):
            raise ValueError(f"{task} has no camera(s) {sorted(unknown)}; available: {all_cams}")
        self.task = task
        self.obs_type = obs_type
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.control_mode = control_mode
        self.cameras = cams if obs_type == "pixels_agent_pos" else ()
        self.task_description = description
        self._max_episode_steps = int(max_episode_steps or default_steps)
        self.state_dim = state_dim
        self.action_dim = _ACTION_DIM[control_mode]

        import torch

        try:
            import mani_skill.envs  # noqa: F401  (registers the ManiSkill envs)
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError("ManiSkill3 tasks need `pip install mani-skill` (and a Vulkan driver)") from e
        kwargs: dict[str, Any] = dict(
            obs_mode="state+rgb" if self.cameras else "state",
            control_mode=control_mode,
            sim_backend="physx_cpu",
            render_backend="gpu" if torch.cuda.is_available() else "cpu",  # no fallback warning on CPU
            num_envs=1,
            reward_mode=reward_mode,
            render_mode="rgb_array" if render_mode else None,
            max_episode_steps=10**9,  # our own counter truncates
        )
        if self.cameras:
            kwargs["sensor_configs"] = dict(width=self.image_size, height=self.image_size)
        if render_mode:
            kwargs["human_render_camera_configs"] = dict(width=int(render_size), height=int(render_size))
        try:
            self._ms = gym.make(task, **kwargs).unwrapped  # the BaseEnv, batched torch API
        except RuntimeError as e:
            raise RuntimeError(
                f"could not create ManiSkill env {task} on CPU ({e}). ManiSkill needs a Vulkan device even "
                "for CPU simulation; on Debian 12 install Mesa >= 25 lavapipe (see scripts/install_system_deps.sh)."
            ) from e

        obs_spaces: dict[str, gym.Space] = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        }
        if self.cameras:
            img = gym.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
            obs_spaces["pixels"] = gym.spaces.Dict({c: img for c in self.cameras})
        self.observation_space = gym.spaces.Dict(obs_spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self._elapsed = 0

    @property
    def ms_env(self):
        """The ManiSkill ``BaseEnv`` (batched torch API), for privileged state (experts, tests)."""
        return self._ms

    # ------------------------------------------------------------------ conversion helpers
    def _convert_obs(self, obs: Any) -> dict[str, Any]:
        state = obs["state"] if isinstance(obs, dict) else obs
        out: dict[str, Any] = {"agent_pos": _np(state).astype(np.float32)}
        if out["agent_pos"].shape != (self.state_dim,):
            raise RuntimeError(
                f"{self.task}: state has shape {out['agent_pos'].shape}, expected ({self.state_dim},)"
            )
        if self.cameras:
            out["pixels"] = {c: _np(obs["sensor_data"][c]["rgb"]).astype(np.uint8) for c in self.cameras}
        return out

    @staticmethod
    def _convert_info(info: dict) -> dict[str, Any]:
        out = {}
        for k, v in info.items():
            a = _np(v)
            out[k] = a.item() if a.ndim == 0 else a
        out["is_success"] = bool(out.get("success", False))
        return out

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import torch

        super().reset(seed=seed)
        # ManiSkill calls torch.manual_seed inside reset; keep the caller's torch RNG untouched.
        with torch.random.fork_rng(devices=[]):
            _, info = self._ms.reset(seed=seed, options=options)
        obs, fresh = reset_state_without_contacts(self._ms)
        info = {**info, **fresh}
        self._elapsed = 0
        return self._convert_obs(obs), self._convert_info(info)

    def step(self, action):
        import torch

        a = np.asarray(action, dtype=np.float32)
        if a.shape != (self.action_dim,):
            raise ValueError(
                f"{self.task} ({self.control_mode}) expects an action of shape ({self.action_dim},), got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, -1.0, 1.0)
        obs, reward, terminated, _, info = self._ms.step(torch.from_numpy(a[None]))
        self._elapsed += 1
        info = self._convert_info(info)
        terminated = bool(_np(terminated)) or info["is_success"]
        truncated = (not terminated) and self._elapsed >= self._max_episode_steps
        return self._convert_obs(obs), float(_np(reward)), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            raise RuntimeError(
                f"render() needs render_mode='rgb_array' (this env was made with render_mode={self.render_mode!r})"
            )
        try:
            frame = self._ms.render()
        except Exception as e:  # pragma: no cover - depends on the Vulkan driver
            raise RuntimeError(f"ManiSkill rendering failed on this machine: {e}") from e
        return _np(frame).astype(np.uint8)

    def close(self):
        if getattr(self, "_ms", None) is not None:
            self._ms.close()
            self._ms = None


def make_maniskill_env(
    task: str,
    obs_type: str = "state",
    image_size: int = 64,
    render_mode: str | None = None,
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> ManiSkillEnv:
    """``TaskSpec.make_env`` for a ManiSkill task (extra kwargs go to :class:`ManiSkillEnv`)."""
    return ManiSkillEnv(task, obs_type, image_size, render_mode, max_episode_steps, **kwargs)


def _make_expert(task: str):
    from . import maniskill_experts

    return maniskill_experts.EXPERTS[task]()


for _name, (_mode, _sdim, _cams, _steps, _desc) in _TASKS.items():
    register_task(
        TaskSpec(
            name=_name,
            suite="maniskill",
            description=_desc,
            max_episode_steps=_steps,
            fps=CONTROL_FREQ,
            state_dim=_sdim,
            action_dim=_ACTION_DIM[_mode],
            cameras=_cams,
            make_env=functools.partial(make_maniskill_env, _name),
            make_expert=functools.partial(_make_expert, _name),
        )
    )
