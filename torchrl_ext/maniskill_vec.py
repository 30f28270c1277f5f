"""ManiSkill3's own vectorised simulation as one batched TorchRL env (the GPU path).

:class:`ManiSkillVecEnv` holds *one* ManiSkill env with ``num_envs`` parallel sub-scenes
(``sim_backend="physx_cuda"``: thousands of envs on one GPU, observations and actions stay torch
tensors on the simulation device). It emits exactly the keys and shapes that a ``SerialEnv`` of
:class:`~torchrl_ext.envs.LeRobotGymEnv` over :class:`lerobot_dmpo.envs.maniskill.ManiSkillEnv` emits
(``observation.state`` ``(N, D)``, ``observation.images.<cam>`` ``(N, 3, S, S)`` in ``[0, 1]``,
``is_success``, ``elapsed_steps``, ``reward``, ``done`` / ``terminated`` / ``truncated``, all
``(N, 1)``), so :func:`torchrl_ext.envs.make_dmpo_env` stacks the same transforms on it (the
checkpoint's processors, observation history, chunk execution) and a LeRobot checkpoint fine-tuned
here is the one ``lerobot-eval`` runs on the CPU env.

Same episode conventions as the CPU wrapper: terminated on success, truncated by the wrapper's own
step counter at the task's ``max_episode_steps`` (ManiSkill's time limit disabled), actions clipped
to ``[-1, 1]`` and refused when non-finite. Finished sub-envs are reset individually through
TorchRL's ``"_reset"`` mask (ManiSkill's partial reset, ``options={"env_idx": ...}``); a full reset
after :meth:`set_seed` seeds sub-env ``i`` with ``seed + i``.

With ``sim_backend="physx_cpu"`` ManiSkill allows one env per process only; that case runs the same
code on this machine's CPU (``num_envs=1``) and is what the CPU tests check against the
non-vectorised wrapper. ``physx_cuda`` needs a CUDA GPU; without one the constructor says so.

    env = ManiSkillVecEnv("PickCube-v1", num_envs=1024, sim_backend="physx_cuda")
    dmpo-finetune --task=PickCube-v1 --sim_backend=physx_cuda --num_envs=1024 --device=cuda ...
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from lerobot_dmpo.envs import maniskill as ms_tasks
from lerobot_dmpo.envs.tasks import OBS_TYPES

from .envs import ELAPSED_KEY, SUCCESS_KEY

__all__ = ["SIM_BACKENDS", "ManiSkillVecEnv"]

SIM_BACKENDS = ("physx_cpu", "physx_cuda")


class ManiSkillVecEnv(EnvBase):
    """``num_envs`` ManiSkill sub-envs of one task as a TorchRL env with batch size ``(num_envs,)``.

    Args:
        task: a ManiSkill task of the registry (``PickCube-v1``, ``StackCube-v1``, ``PegInsertionSide-v1``).
        num_envs: parallel sub-envs (``1`` with ``physx_cpu``).
        sim_backend: ``"physx_cuda"`` (GPU) or ``"physx_cpu"``.
        obs_type / image_size / max_episode_steps / reward_mode: as in
            :class:`lerobot_dmpo.envs.maniskill.ManiSkillEnv`.
        device: where the TensorDicts live (default: the simulation's device).
    """

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        *,
        sim_backend: str = "physx_cuda",
        obs_type: str = "state",
        image_size: int = 64,
        max_episode_steps: int | None = None,
        reward_mode: str = "normalized_dense",
        device: str | torch.device | None = None,
    ):
        import gymnasium as gym

        if task not in ms_tasks._TASKS:
            raise ValueError(f"unknown ManiSkill task {task!r}; known: {', '.join(sorted(ms_tasks._TASKS))}")
        if sim_backend not in SIM_BACKENDS:
            raise ValueError(f"sim_backend={sim_backend!r} is unknown; choose one of {SIM_BACKENDS}")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if sim_backend == "physx_cpu" and num_envs != 1:
            raise ValueError(
                f"sim_backend='physx_cpu' simulates one env per process (got num_envs={num_envs}); use "
                "sim_backend='physx_cuda' on a GPU, or the CPU envs (SerialEnv / ParallelEnv / collector workers)"
            )
        if sim_backend == "physx_cuda" and not torch.cuda.is_available():
            raise RuntimeError(
                "sim_backend='physx_cuda' needs a CUDA GPU, and torch.cuda.is_available() is False on this "
                "machine; use the CPU simulation (the default env builder) instead"
            )
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill envs)

        control_mode, state_dim, cams, default_steps, description = ms_tasks._TASKS[task]
        self.task, self.num_envs, self.sim_backend = task, int(num_envs), sim_backend
        self.cameras = tuple(cams) if obs_type == "pixels_agent_pos" else ()
        self.image_size, self.state_dim = int(image_size), state_dim
        self.action_dim = ms_tasks._ACTION_DIM[control_mode]
        self.max_episode_steps = int(max_episode_steps or default_steps)
        self.task_description = description
        kwargs: dict[str, Any] = dict(
            obs_mode="state+rgb" if self.cameras else "state", control_mode=control_mode,
            sim_backend=sim_backend, render_backend="gpu" if torch.cuda.is_available() else "cpu",
            num_envs=self.num_envs, reward_mode=reward_mode, max_episode_steps=10**9,
        )
        if self.cameras:
            kwargs["sensor_configs"] = dict(width=self.image_size, height=self.image_size)
        self._ms = gym.make(task, **kwargs).unwrapped
        sim_device = torch.device(self._ms.device)
        super().__init__(device=device if device is not None else sim_device, batch_size=torch.Size([self.num_envs]))
        self._sim_device = sim_device
        self._elapsed = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
        self._seed: int | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        obs = {"observation.state": Unbounded((n, self.state_dim), dtype=torch.float32, device=dev)}
        for c in self.cameras:
            obs[f"observation.images.{c}"] = Bounded(0.0, 1.0, (n, 3, self.image_size, self.image_size),
                                                     dtype=torch.float32, device=dev)
        obs[SUCCESS_KEY] = Categorical(2, (n, 1), dtype=torch.bool, device=dev)
        obs[ELAPSED_KEY] = Unbounded((n, 1), dtype=torch.int64, device=dev)
        self.observation_spec = Composite(obs, shape=(n,), device=dev)
        self.action_spec = Bounded(-1.0, 1.0, (n, self.action_dim), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            shape=(n,), device=dev,
        )

    # ------------------------------------------------------------------ conversion
    def _obs(self, obs: Any, success: torch.Tensor) -> dict[str, torch.Tensor]:
        state = obs["state"] if isinstance(obs, dict) else obs
        out = {"observation.state": torch.as_tensor(state).to(self.device, torch.float32).reshape(self.num_envs, -1)}
        if out["observation.state"].shape[-1] != self.state_dim:
            raise RuntimeError(f"{self.task}: state has {out['observation.state'].shape[-1]} values, "
                               f"expected {self.state_dim}")
        for c in self.cameras:
            rgb = torch.as_tensor(obs["sensor_data"][c]["rgb"]).to(self.device)
            out[f"observation.images.{c}"] = rgb.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        out[SUCCESS_KEY] = success.reshape(self.num_envs, 1).to(self.device, torch.bool)
        out[ELAPSED_KEY] = self._elapsed.reshape(self.num_envs, 1).clone()
        return out

    def _success(self, info: dict) -> torch.Tensor:
        s = info.get("success")
        if s is None:
            return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        return torch.as_tensor(s).to(self.device, torch.bool).reshape(self.num_envs)

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).to(self.device, torch.bool)
        seed, self._seed = self._seed, None
        with torch.random.fork_rng(devices=[]):  # ManiSkill reseeds the global torch RNG in reset
            if mask is not None and not bool(mask.any()):  # nothing to reset: the current state
                info = self._ms.get_info()
                obs = self._ms.get_obs(info)
                mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            elif mask is None or bool(mask.all()):
                seeds = None if seed is None else [seed + i for i in range(self.num_envs)]
                obs, info = self._ms.reset(seed=seeds if self.num_envs > 1 else seed)
                mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
            else:
                idx = mask.nonzero().flatten().to(self._sim_device)
                obs, info = self._ms.reset(options={"env_idx": idx})
        if self.sim_backend == "physx_cpu" and bool(mask.any()):
            obs, fresh = ms_tasks.reset_state_without_contacts(self._ms)  # as the single-env wrapper
            info = {**info, **fresh}
        self._elapsed[mask] = 0
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return TensorDict({**self._obs(obs, self._success(info)),
                           "done": false, "terminated": false.clone(), "truncated": false.clone()},
                          batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").to(torch.float32)
        if not torch.isfinite(action).all():
            raise ValueError(f"action contains NaN or inf: {action}")
        action = action.clamp(-1.0, 1.0).reshape(self.num_envs, self.action_dim).to(self._sim_device)
        obs, reward, terminated, _, info = self._ms.step(action)
        self._elapsed += 1
        success = self._success(info)
        terminated = torch.as_tensor(terminated).to(self.device, torch.bool).reshape(self.num_envs) | success
        truncated = ~terminated & (self._elapsed >= self.max_episode_steps)
        col = (self.num_envs, 1)
        return TensorDict(
            {**self._obs(obs, success),
             "reward": torch.as_tensor(reward).to(self.device, torch.float32).reshape(col),
             "done": (terminated | truncated).reshape(col), "terminated": terminated.reshape(col),
             "truncated": truncated.reshape(col)},
            batch_size=self.batch_size, device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            if getattr(self, "_ms", None) is not None:
                self._ms.close()
                self._ms = None
        finally:
            super().close(raise_if_closed=raise_if_closed)
