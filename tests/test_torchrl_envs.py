"""TorchRL env builders: LeRobot keys, checkpoint processors, chunk execution, success / time limits."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_ext.actors import DMPOActor
from torchrl_ext.envs import LeRobotGymEnv, ToyReachEnv, make_dmpo_env, task_env_factory
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


class _SpyEnv(ToyReachEnv):
    """Records the raw actions it receives."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.asarray(action).copy())
        return super().step(action)


def _actor(state_dim=4, action_dim=2, **kw):
    pol, pre, post = tiny_dmpo_policy(state_dim, action_dim, **kw)
    return DMPOActor(pol, preprocessor=pre, postprocessor=post)


def test_base_env_specs_and_keys():
    env = LeRobotGymEnv(ToyReachEnv())
    check_env_specs(env)
    td = env.reset()
    assert set(td.keys()) >= {"observation.state", "is_success", "done", "terminated", "truncated"}
    assert td["observation.state"].dtype == torch.float32 and td["observation.state"].shape == (4,)


def test_transformed_env_specs_and_chunk_execution():
    actor = _actor(horizon=4, n_action_steps=3)
    env = make_dmpo_env("toy_reach", actor, num_envs=2)
    check_env_specs(env)
    env.set_seed(0)
    ro = env.rollout(12, actor, break_when_any_done=False)
    # 30 env steps per episode, 3 per decision -> done at decision 10, then auto-reset
    done = ro["next", "done"].squeeze(-1)
    assert done[:, 9].all() and not done[:, :9].any()
    assert (ro["next", "step_count"][:, 9] == 10).all()
    # chunk rewards are sums of 3 dense rewards (each in [-2.83, 0])
    assert (ro["next", "reward"] <= 0).all() and (ro["next", "reward"] >= -3 * 2.9).all()
    assert torch.allclose(ro["next", "episode_reward"][:, 9], ro["next", "reward"][:, :10].sum(1))


def test_processors_normalise_obs_and_unnormalise_actions():
    # non-trivial stats: state in [-2, 2], actions in [-0.5, 0.5] (env units)
    actor = _actor(state_low=-2.0, state_high=2.0, action_low=-0.5, action_high=0.5, n_action_steps=2)
    spy = _SpyEnv()
    env = make_dmpo_env(lambda: LeRobotGymEnv(spy), actor)
    td = env.reset()
    raw = spy._obs()["agent_pos"]
    torch.testing.assert_close(td["observation.state"], torch.as_tensor(raw) / 2.0)  # min-max to [-1, 1]
    td["action"] = torch.tensor([[1.0, -1.0], [3.0, 0.0]])  # normalised; 3.0 is out of range
    env.step(td)
    np.testing.assert_allclose(spy.received[0], [0.5, -0.5], atol=1e-6)
    np.testing.assert_allclose(spy.received[1], [0.5, 0.0], atol=1e-6)  # clamped to the action range


def test_success_terminates_and_time_limit():
    class _Instant(ToyReachEnv):
        def reset(self, *, seed=None, options=None):
            obs, info = super().reset(seed=seed)
            self._goal = self._pos.copy() + np.float32(0.15)
            return self._obs(), info

    actor = _actor(n_action_steps=2)
    env = make_dmpo_env(lambda: LeRobotGymEnv(_Instant()), actor)
    env.set_seed(0)
    td = env.reset()
    td["action"] = torch.ones(2, 2)  # 2 steps of +0.1 along both axes: reaches the goal
    out = env.step(td)["next"]
    assert out["is_success"].item() and out["terminated"].item() and out["done"].item()
    # time limit from the builder (env steps): 5 env steps = 3 decisions of 2 (last one cut short)
    env2 = make_dmpo_env(task_env_factory("toy_reach", max_episode_steps=5), actor)
    env2.set_seed(0)
    torch.manual_seed(0)
    ro = env2.rollout(10, actor)
    assert ro.shape[-1] == 3 and ro["next", "truncated"][-1].item() and not ro["next", "terminated"].any()


def test_observation_history_with_catframes():
    actor = _actor(horizon=4, n_action_steps=2, n_obs_steps=2)
    env = make_dmpo_env("toy_reach", actor)
    env.set_seed(0)  # seeded: an unseeded start could reach the goal at once and end the rollout early
    torch.manual_seed(0)
    ro = env.rollout(4, actor)
    assert ro["observation.state"].shape == (4, 2, 4)
    obs = ro["observation.state"]
    # after the reset the first frame is repeated (LeRobot's queues do the same) ...
    torch.testing.assert_close(obs[0, 0], obs[0, 1])
    # ... then frames are consecutive *env* steps: the older frame of decision 1 is the
    # intermediate state after the first of the 2 executed actions, not decision 0's observation
    torch.testing.assert_close(obs[1], ro["next", "observation.state"][0])
    assert not torch.allclose(obs[1, 0], obs[0, 1])


def test_executed_env_steps_count_chunks_cut_short():
    from torchrl.collectors import Collector

    from torchrl_ext.envs import executed_env_steps

    actor = _actor(n_action_steps=2)
    # 5 env steps per episode = 3 decisions (2 + 2 + 1): 6 decisions are 2 episodes, 10 env steps
    env = make_dmpo_env(task_env_factory("toy_reach", max_episode_steps=5, reward_type="sparse", success_radius=0.0),
                        actor)
    env.set_seed(0)
    torch.manual_seed(0)
    collector = Collector(env, actor, frames_per_batch=6, total_frames=6)
    data = next(iter(collector))
    collector.shutdown()
    assert int(data["next", "done"].sum()) == 2
    assert executed_env_steps(data) == 10 and data.numel() * actor.n_action_steps == 12
    with pytest.raises(KeyError, match="elapsed_steps"):
        executed_env_steps(data.exclude(("next", "elapsed_steps")))


def test_parallel_env_and_collector():
    from torchrl.collectors import Collector

    actor = _actor()
    env = make_dmpo_env("toy_reach", actor, num_envs=2, parallel=True)
    env.set_seed(0)
    try:
        collector = Collector(env, actor, frames_per_batch=8, total_frames=8)
        data = next(iter(collector))
        collector.shutdown()
    finally:
        if not env.is_closed:
            env.close()
    assert data.batch_size == (2, 4) and data["action"].shape == (2, 4, 2, 2)
    assert torch.isfinite(data["next", "reward"]).all()


def test_fetch_reach_matches_lerobot_observation():
    from lerobot.envs.utils import preprocess_observation

    from lerobot_dmpo.envs.tasks import get_task

    spec = get_task("FetchReach-v4")
    actor = _actor(spec.state_dim, spec.action_dim, state_low=-3.0, state_high=3.0)
    env = make_dmpo_env("FetchReach-v4", actor)
    check_env_specs(env)
    env.set_seed(3)
    td = env.reset()
    raw_env = spec.make_env(obs_type="state")
    raw, _ = raw_env.reset(seed=3)
    expected = preprocess_observation({"agent_pos": raw["agent_pos"][None]})["observation.state"][0] / 3.0
    torch.testing.assert_close(td["observation.state"], expected)
    torch.manual_seed(0)
    ro = env.rollout(3, actor)
    assert ro["next", "is_success"].dtype == torch.bool
    raw_env.close()
    env.close()


def test_fetch_reach_pixels_policy_gets_images():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.modeling_dmpo import DMPOPolicy
    from lerobot_dmpo.processor_dmpo import make_dmpo_pre_post_processors

    cfg = DMPOConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (13,)),
                        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        hidden_dim=32, num_blocks=1, vit_width=32, vit_heads=2, image_embed_dim=16, n_obs_steps=1, horizon=4,
        n_action_steps=2, device="cpu",
    )
    one = {"min": -torch.ones(13), "max": torch.ones(13)}
    pre, post = make_dmpo_pre_post_processors(cfg, {"observation.state": one,
                                                    "action": {"min": -torch.ones(4), "max": torch.ones(4)}})
    torch.manual_seed(0)
    actor = DMPOActor(DMPOPolicy(cfg), preprocessor=pre, postprocessor=post)
    env = make_dmpo_env("FetchReach-v4", actor)
    env.set_seed(0)  # seeded, and two steps whatever happens: a random start can end an episode at once
    ro = env.rollout(2, actor, break_when_any_done=False)
    img = ro["observation.images.front"]
    assert img.shape == (2, 3, 32, 32) and img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1
    env.close()


def test_maniskill_pick_cube_state():
    from lerobot_dmpo.envs.tasks import get_task

    spec = get_task("PickCube-v1")
    try:
        base = task_env_factory("PickCube-v1")()
    except Exception as err:  # no Vulkan device on this machine
        pytest.skip(f"ManiSkill unavailable: {err}")
    base.close()
    actor = _actor(spec.state_dim, spec.action_dim)
    env = make_dmpo_env("PickCube-v1", actor, max_episode_steps=6)
    env.set_seed(0)
    torch.manual_seed(0)
    ro = env.rollout(10, actor)
    assert ro.shape[-1] == 3 and ro["next", "truncated"][-1].item()
    assert ro["observation.state"].shape == (3, spec.state_dim)
    env.close()


def test_gym_env_without_dict_space_is_rejected():
    with pytest.raises(TypeError, match="agent_pos"):
        LeRobotGymEnv(gym.make("Pendulum-v1"))


def test_chunk_cut_short_in_one_env_of_a_batch_keeps_its_history_and_raw_frames():
    """One env of two ends inside a chunk: the batched env fills its unstepped rows from the base
    env's own raw frames (not the normalised history the policy sees; before, the step failed)."""
    from torchrl_ext.envs import task_env_factory

    actor = _actor(horizon=4, n_action_steps=3, n_obs_steps=2)
    factories = [task_env_factory("toy_reach", max_episode_steps=2), task_env_factory("toy_reach", max_episode_steps=50)]
    calls = {"n": 0}

    def env_fn():  # alternating time limits; a probe call by SerialEnv still leaves one of each
        calls["n"] += 1
        return factories[(calls["n"] - 1) % 2]()

    env = make_dmpo_env(env_fn, actor, num_envs=2)
    env.set_seed(0)
    c = torch.tensor([0.5, -0.5])

    def policy(td):
        return td.set("action", c.expand(*td.batch_size, 3, 2).clone())

    ro = env.rollout(1, policy, break_when_any_done=False)
    obs, nxt = ro["observation.state"][:, 0], ro["next", "observation.state"][:, 0]  # (2 envs, 2 frames, 4)
    done = ro["next", "done"][:, 0, 0]
    assert done.tolist().count(True) == 1  # exactly the env with the 2-step limit
    a, b = int(done.nonzero()), int((~done).nonzero())
    step = 0.1 * c  # toy_reach moves by 0.1 * action; identity normalisation in tiny_dmpo_policy
    start_a, start_b = obs[a, -1, :2], obs[b, -1, :2]
    # env a executed 2 of the 3 actions: its final frame is the state after step 2 (its older frame
    # repeats it, since CatFrames also sees the unstepped third sub-step: README, known limitations)
    torch.testing.assert_close(nxt[a, -1, :2], (start_a + 2 * step).clamp(-1, 1))
    # env b executed all 3
    torch.testing.assert_close(nxt[b, :, :2], torch.stack([start_b + 2 * step, start_b + 3 * step]).clamp(-1, 1))
    torch.testing.assert_close(nxt[:, :, 2:], obs[:, :, 2:])  # the goals do not move
    env.close()

    # every env ends inside the chunk: TorchRL skips the last sub-step itself and copies the frames it
    # was given; the history keeps its shape over resets (a collector's stack of steps needs it)
    both = make_dmpo_env(factories[0], actor, num_envs=2)
    both.set_seed(0)
    ro = both.rollout(3, policy, break_when_any_done=False)
    assert ro["observation.state"].shape == (2, 3, 2, 4) and ro["next", "observation.state"].shape == (2, 3, 2, 4)
    assert ro["next", "done"].all()
    torch.testing.assert_close(ro["next", "observation.state"][:, 0, -1, :2],
                               (ro["observation.state"][:, 0, -1, :2] + 2 * step).clamp(-1, 1))
    both.close()
