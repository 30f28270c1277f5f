"""TorchRL environments for DMPO fine-tuning, in LeRobot's observation layout.

Pipeline built by :func:`make_dmpo_env` (outermost last)::

    LeRobotGymEnv(task env)            raw LeRobot keys: observation.state (float32, env units),
       or ParallelEnv/SerialEnv of it   observation.images.<cam> (float [0, 1], C x H x W),
                                        observation.environment_state; "is_success"; time limit
    -> RawObservationCache              gives the base env back its own raw observations on the way
                                        in (a batch whose chunk ends early in some envs)
    -> LeRobotProcessorTransform       the checkpoint's *preprocessor* normalises the observations;
                                        on the way in, the normalised action is clamped to the
                                        policy's range and the *postprocessor* unnormalises it
    -> CatFrames (n_obs_steps > 1)      observation history (B, n_obs_steps, ...), first frame
                                        repeated after a reset like LeRobot's observation queues
    -> MultiAction (torchrl)            executes the policy's chunk (n_action_steps, A) as
                                        n_action_steps env steps, stops at done, sums rewards
    -> StepCounter, RewardSum           macro-step counter and episode return ("episode_reward")
    -> InitTracker                      "is_init" (TorchRL's collector expects it)

So a DMPO actor sees exactly the tensors ``lerobot-eval`` gives the policy, and the actions it
emits are unnormalised by the same LeRobot pipeline: the fine-tuned policy stays a valid LeRobot
checkpoint. The base env is a small dedicated :class:`~torchrl.envs.EnvBase` rather than
``GymWrapper``: the task envs follow one fixed convention (``agent_pos`` / ``pixels`` dicts,
``info["is_success"]``, own time limit) and the wrapper maps it once, with no batch-size
inference.

``is_success`` after a macro step is the success flag of its last executed env step; task envs
terminate on success, so an episode succeeded iff its final ``("next", "is_success")`` is true.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    CatFrames,
    Compose,
    EnvBase,
    InitTracker,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.transforms import MultiAction

__all__ = [
    "LeRobotGymEnv",
    "LeRobotProcessorTransform",
    "SparseSuccessReward",
    "ToyReachEnv",
    "make_base_env",
    "make_dmpo_env",
    "task_env_factory",
]

ELAPSED_KEY = "elapsed_steps"
REWARDS = ("env", "sparse")
SUCCESS_KEY = "is_success"


# ----------------------------------------------------------------------------- base env
def _lerobot_obs(obs: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Task-env observation -> LeRobot keys, exactly as ``lerobot-eval`` does it (unbatched)."""
    from lerobot.envs.utils import preprocess_observation

    batched = {}
    for k, v in obs.items():
        if isinstance(v, dict):
            batched[k] = {kk: np.asarray(vv)[None] for kk, vv in v.items()}
        else:
            batched[k] = np.asarray(v)[None]
    return {k: v[0] for k, v in preprocess_observation(batched).items() if isinstance(v, torch.Tensor)}


class LeRobotGymEnv(EnvBase):
    """One (non-vectorised) gymnasium env in the task conventions of ``lerobot_dmpo.envs.tasks``.

    Observations come out under LeRobot's keys, unnormalised; the action is the env's own
    (``(action_dim,)``, usually in ``[-1, 1]``). ``("next", "is_success")`` is ``info["is_success"]``;
    episodes end when the env terminates / truncates, or after ``max_episode_steps`` env steps
    (default: the env's ``_max_episode_steps``).

    Args:
        env: a ``gymnasium.Env`` or a zero-argument callable returning one (picklable callables
            make the env usable in ``ParallelEnv``).
    """

    def __init__(
        self,
        env: gym.Env | Callable[[], gym.Env],
        *,
        max_episode_steps: int | None = None,
        device: str | torch.device = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        self._env = env if isinstance(env, gym.Env) else env()
        self.max_episode_steps = int(max_episode_steps or getattr(self._env, "_max_episode_steps", 0) or 0) or None
        self.task_description = getattr(self._env, "task_description", "")
        self._seed: int | None = None
        self._elapsed = 0
        self._make_specs()

    def _make_specs(self) -> None:
        space = self._env.observation_space
        if not isinstance(space, gym.spaces.Dict):
            raise TypeError(
                "LeRobotGymEnv needs a dict observation space with 'agent_pos' (and optional 'pixels' / "
                f"'environment_state'), got {space}"
            )
        sample = {k: s.sample() if not isinstance(s, gym.spaces.Dict) else {kk: ss.sample() for kk, ss in s.items()}
                  for k, s in space.items()}
        obs = _lerobot_obs(sample)
        specs = {}
        for key, value in obs.items():
            if key.startswith("observation.images."):
                specs[key] = Bounded(0.0, 1.0, value.shape, dtype=torch.float32, device=self.device)
            else:
                specs[key] = Unbounded(value.shape, dtype=torch.float32, device=self.device)
        specs[SUCCESS_KEY] = Categorical(2, (1,), dtype=torch.bool, device=self.device)
        # env steps since the reset: next - current = env steps one (chunk) step really executed
        specs[ELAPSED_KEY] = Unbounded((1,), dtype=torch.int64, device=self.device)
        self.observation_spec = Composite(specs, device=self.device)
        aspace = self._env.action_space
        self.action_spec = Bounded(
            torch.as_tensor(aspace.low, dtype=torch.float32), torch.as_tensor(aspace.high, dtype=torch.float32),
            aspace.shape, dtype=torch.float32, device=self.device,
        )
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )

    def _obs_td(self, obs: dict[str, Any], success: bool) -> dict[str, torch.Tensor]:
        out = {k: v.to(self.device, torch.float32) for k, v in _lerobot_obs(obs).items()}
        out[SUCCESS_KEY] = torch.tensor([bool(success)], device=self.device)
        out[ELAPSED_KEY] = torch.tensor([self._elapsed], dtype=torch.int64, device=self.device)
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed, self._seed = self._seed, None
        obs, info = self._env.reset(seed=seed)
        self._elapsed = 0  # before _obs_td, which reports it
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {**self._obs_td(obs, info.get(SUCCESS_KEY, False)), "done": false, "terminated": false.clone(),
             "truncated": false.clone()},
            batch_size=[], device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float32)
        obs, reward, terminated, truncated, info = self._env.step(action)
        self._elapsed += 1
        if self.max_episode_steps is not None and self._elapsed >= self.max_episode_steps:
            truncated = True
        terminated, truncated = bool(terminated), bool(truncated) and not bool(terminated)
        dev = self.device
        return TensorDict(
            {
                **self._obs_td(obs, info.get(SUCCESS_KEY, False)),
                "reward": torch.tensor([float(reward)], dtype=torch.float32, device=dev),
                "done": torch.tensor([terminated or truncated], device=dev),
                "terminated": torch.tensor([terminated], device=dev),
                "truncated": torch.tensor([truncated], device=dev),
            },
            batch_size=[], device=dev,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        if seed is not None:
            self._env.action_space.seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            self._env.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)


# ----------------------------------------------------------------------------- processors
def _flat_call(fn, tensors: dict[str, torch.Tensor], batch: torch.Size, feature_ndims: dict[str, int]):
    flat = {k: v.reshape(-1, *v.shape[v.ndim - feature_ndims[k]:]) for k, v in tensors.items()}
    out = fn(flat)
    return {k: out[k].reshape((*batch, *out[k].shape[1:])) for k in tensors}


class RawObservationCache(Transform):
    """Innermost transform: hands the base env its own last observations on the way in.

    When ``MultiAction`` steps only the envs that are not done yet (a chunk cut short in one env of a
    batch), a batched env fills the rows it did not step with the observations of the tensordict it
    was given. Those are the *transformed* ones (normalised, with the ``n_obs_steps`` history axis):
    a history has another shape than a raw frame (the step fails), and a normalised frame would be
    normalised a second time on the way out. This transform keeps the raw observations the base
    env returned last and puts them back, under the same keys, into the (shallow-copied) tensordict
    that goes down to the base env, only when some but not all envs are stepped (with none stepped,
    ``TransformedEnv`` copies the input frames into ``"next"`` as they are, so they must stay the
    transformed ones). Nothing is added to the data the collector sees.
    """

    def __init__(self, observation_keys: Sequence[str]):
        super().__init__(in_keys=list(observation_keys), out_keys=list(observation_keys))
        self._raw: dict[str, torch.Tensor] = {}

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = next_tensordict.get(key, None)
            if value is not None:
                self._raw[key] = value.clone()
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # only for a partial step: with every env stepped the base env ignores the input frames, and
        # with none stepped TransformedEnv copies them (transformed, as they are) into "next" itself
        step = tensordict.get("_step", None)
        if step is None or bool(step.all()) or not bool(step.any()):
            return tensordict
        for key, value in self._raw.items():
            if key in tensordict.keys() and value.shape[: tensordict.batch_dims] == tensordict.batch_size:
                tensordict.set(key, value)
        return tensordict


class LeRobotProcessorTransform(Transform):
    """Apply a checkpoint's LeRobot processors inside a TorchRL env.

    Forward (observations): the *preprocessor* pipeline (``policy_preprocessor.json``: rename,
    batch, device, normalise) maps the raw LeRobot observation keys to the normalised ones the
    policy reads, in place. Inverse (actions): the policy's normalised action is clamped to
    ``[-clip, clip]`` and run through the *postprocessor* (unnormalise, to cpu), then handed to the
    base env. The policy-facing action spec becomes ``Bounded(-clip, clip)``.
    """

    def __init__(
        self,
        preprocessor: Any,
        postprocessor: Any,
        observation_keys: Sequence[str],
        *,
        action_key: str = "action",
        clip: float = 1.0,
    ):
        super().__init__(in_keys=list(observation_keys), out_keys=list(observation_keys),
                         in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.clip = float(clip)
        self._ndims: dict[str, int] = {k: (3 if k.startswith("observation.images.") else 1) for k in observation_keys}

    def _normalise(self, td: TensorDictBase) -> TensorDictBase:
        keys = [k for k in self.in_keys if k in td.keys()]
        if not keys:
            return td
        tensors = {k: td.get(k) for k in keys}
        device = tensors[keys[0]].device

        def run(flat):
            out = self.preprocessor(dict(flat))
            return {k: torch.as_tensor(out[k]).to(device, torch.float32) for k in flat}

        for k, v in _flat_call(run, tensors, td.batch_size, self._ndims).items():
            td.set(k, v)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._normalise(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._normalise(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys_inv[0]
        a = tensordict.get(key)
        device, shape = a.device, a.shape
        raw = self.postprocessor(a.clamp(-self.clip, self.clip).reshape(-1, shape[-1]))
        tensordict = tensordict.clone(False)
        tensordict.set(key, torch.as_tensor(raw).to(device, torch.float32).reshape(shape))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in observation_spec.keys(True, True):
                old = observation_spec[key]
                observation_spec[key] = Unbounded(old.shape, dtype=torch.float32, device=old.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        key = self.in_keys_inv[0]
        spec = input_spec["full_action_spec"][key]
        input_spec["full_action_spec"][key] = Bounded(-self.clip, self.clip, spec.shape, dtype=torch.float32,
                                                       device=spec.device)
        return input_spec


# ----------------------------------------------------------------------------- toy task
class ToyReachEnv(gym.Env):
    """A tiny task in the package's env conventions, for tests and smoke runs (no simulator).

    A point in ``[-1, 1]^2`` must reach a goal: ``agent_pos = (pos, goal)``, action = velocity in
    ``[-1, 1]^2`` (0.1 per step), reward ``-||pos - goal||`` (dense) or 1 on success (sparse),
    success (and termination) when closer than ``success_radius``; ``max_episode_steps`` 30.
    """

    metadata = {"render_modes": []}

    def __init__(self, max_episode_steps: int = 30, reward_type: str = "dense", success_radius: float = 0.1):
        self._max_episode_steps = max_episode_steps
        self.reward_type, self.success_radius = reward_type, success_radius
        self.task_description = "Move the point to the goal."
        self.observation_space = gym.spaces.Dict(
            {"agent_pos": gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._pos = np.zeros(2, np.float32)
        self._goal = np.zeros(2, np.float32)
        self._t = 0

    def _obs(self):
        return {"agent_pos": np.concatenate([self._pos, self._goal]).astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        self._goal = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        self._t = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float32).reshape(2), -1, 1)
        self._pos = np.clip(self._pos + 0.1 * a, -1, 1).astype(np.float32)
        self._t += 1
        dist = float(np.linalg.norm(self._pos - self._goal))
        success = dist < self.success_radius
        reward = float(success) if self.reward_type == "sparse" else -dist
        truncated = (not success) and self._t >= self._max_episode_steps
        return self._obs(), reward, success, truncated, {"is_success": success}

    def expert_action(self) -> np.ndarray:
        d = self._goal - self._pos
        return np.clip(d / 0.1, -1, 1).astype(np.float32)


# ----------------------------------------------------------------------------- builders
def _make_task_gym_env(task: str, obs_type: str, image_size: int, task_kwargs: dict[str, Any]) -> gym.Env:
    if task == "toy_reach":
        return ToyReachEnv(**task_kwargs)
    from lerobot_dmpo.envs.tasks import get_task

    return get_task(task).make_env(obs_type=obs_type, image_size=image_size, **task_kwargs)


def task_env_factory(
    task: str, *, obs_type: str = "state", image_size: int = 64, max_episode_steps: int | None = None,
    device: str = "cpu", **task_kwargs: Any,
) -> Callable[[], LeRobotGymEnv]:
    """Picklable zero-argument factory of a :class:`LeRobotGymEnv` for a registry task
    (``lerobot_dmpo.envs.tasks``) or the built-in ``"toy_reach"``."""
    return functools.partial(_build_base, task, obs_type, image_size, max_episode_steps, device, task_kwargs)


def _build_base(task, obs_type, image_size, max_episode_steps, device, task_kwargs) -> LeRobotGymEnv:
    if max_episode_steps is not None and task != "toy_reach":
        task_kwargs = {**task_kwargs, "max_episode_steps": max_episode_steps}
    env = _make_task_gym_env(task, obs_type, image_size, task_kwargs)
    return LeRobotGymEnv(env, max_episode_steps=max_episode_steps, device=device)


def make_base_env(
    env_fn: Callable[[], EnvBase], num_envs: int = 1, *, parallel: bool = False
) -> EnvBase:
    """``env_fn()`` itself, or ``num_envs`` copies in a ``SerialEnv`` / ``ParallelEnv``."""
    if num_envs == 1 and not parallel:
        return env_fn()
    cls = ParallelEnv if parallel else SerialEnv
    return cls(num_envs, env_fn)


def _obs_image_size(policy_cfg) -> int:
    for ft in policy_cfg.image_features.values():
        return int(ft.shape[-1])
    return 64


class SparseSuccessReward(Transform):
    """Replace the task's reward by ``1.0`` on the env step that succeeds (``is_success``) and ``0.0``
    otherwise, per env step (before :class:`~torchrl.envs.transforms.MultiAction` sums a chunk's)."""

    def __init__(self):
        super().__init__(in_keys=[SUCCESS_KEY], out_keys=["reward"])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        success = next_tensordict.get(SUCCESS_KEY)
        reward = next_tensordict.get("reward")
        next_tensordict.set("reward", success.to(reward.dtype).reshape(reward.shape))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def make_dmpo_env(
    task: str | Callable[[], EnvBase],
    actor,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    max_episode_steps: int | None = None,
    device: str = "cpu",
    check: bool = True,
    reward: str = "env",
    **task_kwargs: Any,
) -> TransformedEnv:
    """TorchRL env for fine-tuning ``actor`` (a :class:`~torchrl_ext.actors.DMPOActor` with its
    checkpoint's processors) on ``task``: see the module docstring for the transform stack.

    Args:
        task: a registry task name (``"PickCube-v1"``, ``"FetchReach-v4"``, ...; pixels are used
            when the policy has image inputs), ``"toy_reach"``, or a zero-argument callable returning
            an unbatched :class:`LeRobotGymEnv`-like EnvBase (raw LeRobot keys, env action units).
        num_envs / parallel: ``num_envs`` copies in a ``SerialEnv`` (or ``ParallelEnv``).
        max_episode_steps: time limit in env steps (default: the task's).
        check: verify observation keys / shapes and the action size against the policy.
        reward: ``"env"`` (the task's reward) or ``"sparse"`` (1.0 on the step that succeeds, else 0.0:
            the reward ``dmpo-record --reward=sparse`` stores, for Q-learning on recorded data).
    """
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {list(REWARDS)}, got {reward!r}")
    if actor.preprocessor is None or actor.postprocessor is None:
        raise ValueError(
            "the actor has no LeRobot processors: build it with DMPOActor.from_pretrained(...) or pass "
            "preprocessor= / postprocessor= (the normalisation must be the checkpoint's)"
        )
    cfg = actor.config
    if callable(task) and not isinstance(task, str):
        env_fn = task
    else:
        obs_type = "pixels_agent_pos" if cfg.image_features else "state"
        env_fn = task_env_factory(task, obs_type=obs_type, image_size=_obs_image_size(cfg),
                                  max_episode_steps=max_episode_steps, device=device, **task_kwargs)
    base = make_base_env(env_fn, num_envs, parallel=parallel)
    if check:
        _check_base_env(base, actor)
    obs_keys = list(actor.observation_keys)
    transforms: list[Transform] = [
        RawObservationCache(obs_keys),
        LeRobotProcessorTransform(actor.preprocessor, actor.postprocessor, obs_keys, clip=cfg.clip_sample_range)
    ]
    if reward == "sparse":
        transforms.append(SparseSuccessReward())
    if cfg.n_obs_steps > 1:
        transforms += _history_transforms(obs_keys, cfg.n_obs_steps)
    transforms += [
        MultiAction(dim=1, stack_rewards=False, reward_aggregation="sum"),
        StepCounter(),
        RewardSum(),
        InitTracker(),
    ]
    env = TransformedEnv(base, Compose(*transforms))
    if check:
        actor.check_env(env)
    return env


def make_gaussian_envs(
    task: str, *, num_envs: int, seed: int, norm_steps: int = 1024, max_episode_steps: int | None = None,
    parallel: bool = False, device: str = "cpu", obs_norm: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[EnvBase, EnvBase, dict[str, Any]]:
    """Training and evaluation envs for TorchRL's Gaussian PPO from scratch (no checkpoint): the task's
    state observation standardised with TorchRL's ``ObservationNorm`` from ``norm_steps`` random-action
    steps (env seeds from ``seed + 2,000,000``; they count in the budget), one action per env step.

    ``obs_norm=(loc, scale)`` reuses known statistics (a resumed run). Returns ``(env, eval_env, info)``
    with ``info = {"obs_key", "loc", "scale", "probe_steps", "make_env"}``; ``info["make_env"](n, parallel)``
    builds more such envs and is picklable (for collector worker processes).
    """
    obs_key = "observation.state"
    env_fn = task_env_factory(task, max_episode_steps=max_episode_steps, device=device)
    probe_steps = 0
    if obs_norm is None:
        probe = make_base_env(env_fn, num_envs)
        probe.set_seed(seed + 2_000_000)
        ro = probe.rollout(max(1, norm_steps // num_envs), break_when_any_done=False)  # random actions
        probe.close()
        obs = ro[obs_key].reshape(-1, ro[obs_key].shape[-1])
        obs_norm = (obs.mean(0), obs.std(0).clamp_min(1e-2))
        probe_steps = int(obs.shape[0])
    loc, scale = obs_norm
    # picklable (module-level function + partial): collector worker processes build their envs with it
    make = functools.partial(_gaussian_env, env_fn, obs_key, loc.clone(), scale.clone())
    info = {"obs_key": obs_key, "loc": loc, "scale": scale, "probe_steps": probe_steps, "make_env": make}
    return make(num_envs, parallel), make(1, False), info


def _gaussian_env(env_fn, obs_key: str, loc: torch.Tensor, scale: torch.Tensor, num_envs: int,
                  parallel: bool = False) -> TransformedEnv:
    """``make_gaussian_envs``' env: ``num_envs`` copies of ``env_fn()`` with fixed observation statistics."""
    from torchrl.envs import ObservationNorm

    return TransformedEnv(make_base_env(env_fn, num_envs, parallel=parallel), Compose(
        ObservationNorm(loc=loc.clone(), scale=scale.clone(), in_keys=[obs_key], standard_normal=True),
        StepCounter(), RewardSum(), InitTracker()))


def executed_env_steps(data: TensorDictBase) -> int:
    """Env steps a batch of collected (chunk) steps really executed: a chunk cut short by the end of an
    episode counts the steps it ran, not ``n_action_steps`` (from ``elapsed_steps``, which
    :class:`LeRobotGymEnv` reports)."""
    if ("next", ELAPSED_KEY) not in data.keys(True, True):
        raise KeyError(f"the collected data has no ('next', {ELAPSED_KEY!r}); build the env with make_dmpo_env "
                       "over a LeRobotGymEnv (which counts env steps)")
    return int((data["next", ELAPSED_KEY] - data[ELAPSED_KEY]).sum())


def _history_transforms(keys: Sequence[str], n: int) -> list[Transform]:
    """Observation history ``(..., n, *feature)`` with TorchRL's CatFrames (first frame repeated after a
    reset, as LeRobot's observation queues do). CatFrames cannot buffer keys containing dots, so each
    key is renamed around it."""
    from torchrl.envs import RenameTransform, UnsqueezeTransform

    out: list[Transform] = []
    for k in keys:
        safe = k.replace(".", "__")
        dim = -4 if k.startswith("observation.images.") else -2
        out += [
            RenameTransform(in_keys=[k], out_keys=[safe]),
            UnsqueezeTransform(dim, in_keys=[safe], out_keys=[safe]),
            CatFrames(N=n, dim=dim, in_keys=[safe], out_keys=[safe], padding="same"),
            RenameTransform(in_keys=[safe], out_keys=[k]),
        ]
    return out


def _check_base_env(base: EnvBase, actor) -> None:
    """Observation keys and action size of the raw env against the policy, before any transform."""
    keys = list(base.observation_spec.keys(True, True))
    nb = base.batch_dims
    for td_key in actor.observation_keys:
        if td_key not in keys:
            raise KeyError(
                f"the policy reads observation {td_key!r} but the env provides {sorted(map(str, keys))}; "
                "the checkpoint was trained on other inputs (state vs pixels, camera names) than this task gives"
            )
        model_key = actor.model_keys[actor.observation_keys.index(td_key)]
        expected = tuple(actor.config.input_features[model_key].shape)
        shape = tuple(base.observation_spec[td_key].shape[nb:])
        if shape != expected:
            raise ValueError(
                f"observation {td_key!r} has shape {shape} in the env but the policy was trained on {expected}; "
                "the checkpoint does not match this task"
            )
    a_shape = tuple(base.full_action_spec["action"].shape[nb:])
    if a_shape != (actor.action_dim,):
        raise ValueError(
            f"action dimension mismatch: the policy outputs {actor.action_dim}-dim actions but the env expects "
            f"shape {a_shape}; the checkpoint does not match this task"
        )
