"""gymnasium-robotics Fetch suite: env conventions and the multimodal scripted experts."""

from __future__ import annotations

import itertools
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from conftest import path_distance

import lerobot_dmpo.envs.gym_robotics as gr  # registers the Fetch tasks
from lerobot_dmpo.envs.tasks import TASKS, ScriptedExpert

PICK = "FetchPickAndPlace-v4"
REACH = "FetchReach-v4"


def run_episode(env, expert, seed: int, strategy: str | None = None, expert_seed: int | None = None):
    """Roll out one expert episode; returns (agent_pos trajectory incl. reset obs, actions, success, strategy)."""
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed if expert_seed is None else expert_seed)
    strategy = expert.reset(env, rng, strategy=strategy)
    states, actions = [obs["agent_pos"]], []
    success = False
    for _ in range(env._max_episode_steps):
        action = expert.act(env, obs)
        obs, reward, terminated, truncated, info = env.step(action)
        states.append(obs["agent_pos"])
        actions.append(action)
        success = success or info["is_success"]
        if terminated or truncated:
            break
    return np.stack(states), np.stack(actions), success, strategy


@pytest.fixture(scope="module")
def pick_env():
    env = TASKS[PICK].make_env()
    yield env
    env.close()


def test_registered_specs():
    spec = TASKS[PICK]
    assert spec.suite == "gymnasium_robotics"
    assert (spec.state_dim, spec.action_dim, spec.fps) == (28, 4, 25)
    assert spec.max_episode_steps == 50 and spec.cameras == ("front",)
    assert isinstance(spec.make_expert(), ScriptedExpert)
    assert len(spec.make_expert().strategies) >= 2
    assert TASKS[REACH].state_dim == 13 and TASKS[REACH].suite == "gymnasium_robotics"


def test_import_does_not_load_simulator():
    code = (
        "import sys, lerobot_dmpo.envs.gym_robotics; from lerobot_dmpo.envs.tasks import TASKS; "
        "bad = [m for m in ('mujoco', 'gymnasium_robotics') if m in sys.modules]; "
        "assert not bad, bad; assert 'FetchPickAndPlace-v4' in TASKS"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.parametrize("name", [PICK, REACH])
def test_obs_shapes_and_attributes(name):
    spec = TASKS[name]
    env = spec.make_env()
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agent_pos"}
    assert obs["agent_pos"].shape == (spec.state_dim,) and obs["agent_pos"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (spec.action_dim,)
    assert isinstance(info["is_success"], bool)
    assert env._max_episode_steps == spec.max_episode_steps
    assert env.task_description == spec.description
    assert env.metadata["render_fps"] == spec.fps
    obs, reward, terminated, truncated, info = env.step(np.zeros(spec.action_dim, np.float32))
    assert obs["agent_pos"].dtype == np.float32 and isinstance(reward, float)
    assert isinstance(info["is_success"], bool) and isinstance(terminated, bool)
    # goal is the tail of agent_pos
    np.testing.assert_allclose(obs["agent_pos"][-3:], env._env.goal, atol=1e-6)
    env.close()


def test_bad_actions_raise(pick_env):
    pick_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(4,\)"):
        pick_env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"\(4,\)"):
        pick_env.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        pick_env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    pick_env.step(np.full(4, 7.0))  # out of range: clipped, not an error
    pick_env.step(np.zeros((1, 4)))  # a batch of one is accepted
    with pytest.raises(ValueError, match="obs_type"):
        TASKS[PICK].make_env(obs_type="rgb")


def test_make_env_is_picklable_and_dense_reward():
    make_env = pickle.loads(pickle.dumps(TASKS[PICK].make_env))  # vector envs ship the factory
    env = make_env(reward_type="dense")
    assert isinstance(env, gr.FetchEnv)
    obs, _ = env.reset(seed=0)
    _, reward, *_ = env.step(np.zeros(4))
    assert reward < 0  # minus the block-goal distance
    env.close()
    with pytest.raises(ValueError, match="reward_type"):
        make_env(reward_type="shaped")


def test_truncation_at_max_episode_steps():
    env = TASKS[PICK].make_env(max_episode_steps=5)
    env.reset(seed=0)
    for i in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        assert not terminated
        assert truncated == (i == 4)
    env.close()


def test_same_seed_same_episode(pick_env):
    expert = TASKS[PICK].make_expert()
    s1, a1, ok1, st1 = run_episode(pick_env, expert, seed=11)
    s2, a2, ok2, st2 = run_episode(pick_env, expert, seed=11)
    assert st1 == st2 and ok1 == ok2
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(a1, a2)
    s3, *_ = run_episode(pick_env, expert, seed=12)
    assert not np.array_equal(s1[0], s3[0])  # another seed: another block / goal


def test_pick_and_place_expert_success_per_strategy(pick_env):
    expert = TASKS[PICK].make_expert()
    rates = {}
    for strategy in expert.strategies:
        results = [run_episode(pick_env, expert, seed, strategy)[2] for seed in range(6)]
        rates[strategy] = float(np.mean(results))
    print("FetchPickAndPlace expert success per strategy (6 episodes each):", rates)
    assert all(r >= 5 / 6 for r in rates.values()), rates  # measured: 100% on 100 seeds each


def test_random_strategy_choice_covers_all(pick_env):
    expert = TASKS[PICK].make_expert()
    chosen = {expert.reset(pick_env, np.random.default_rng(i)) for i in range(40)}
    assert chosen == set(expert.strategies)
    with pytest.raises(ValueError, match="unknown"):
        expert.reset(pick_env, np.random.default_rng(0), strategy="teleport")


def test_pick_and_place_strategies_really_differ(pick_env):
    """Same initial state: strategies change the gripper path far more than per-episode jitter."""
    expert = TASKS[PICK].make_expert()
    within, across = [], {}
    descent_offset = {"top": [], "side": []}
    for seed in range(4):
        paths = {}
        for strategy in expert.strategies:
            s, _, ok, _ = run_episode(pick_env, expert, seed, strategy, expert_seed=100 + seed)
            s_b, _, _, _ = run_episode(pick_env, expert, seed, strategy, expert_seed=200 + seed)
            paths[strategy] = s[:, 0:3]
            within.append(path_distance(s[:, 0:3], s_b[:, 0:3]))
            # x distance gripper - block at the first step the gripper is below block top + 1 cm
            low = np.flatnonzero(s[:, 2] < s[0, 5] + 0.035)[0]
            descent_offset[strategy.split("_")[0]].append(abs(s[low, 0] - s[low, 3]))
        for a, b in itertools.combinations(expert.strategies, 2):
            across.setdefault((a, b), []).append(path_distance(paths[a], paths[b]))
    mean_within = float(np.mean(within))
    mean_across = {k: float(np.mean(v)) for k, v in across.items()}
    print(f"mean path distance within a strategy {mean_within:.4f} m; across:", mean_across)
    # measured: within ~0.006 m; across 0.03 (approach only differs) to 0.09 m
    assert min(mean_across.values()) > 3 * mean_within
    # top descends onto the block, side descends 8-11 cm beside it and slides in
    assert max(descent_offset["top"]) < 0.02 < 0.07 < min(descent_offset["side"]), descent_offset
    # on a table goal, "lift" carries the block 12-18 cm up, "low" only 2-4 cm
    seed = next(k for k in range(20) if pick_env.reset(seed=k)[0]["agent_pos"][27] < 0.43)
    peak = {c: run_episode(pick_env, expert, seed, f"top_{c}")[0][:, 5].max() for c in ("lift", "low")}
    assert peak["lift"] > peak["low"] + 0.07, peak


def test_reach_expert():
    spec = TASKS[REACH]
    env, expert = spec.make_env(), spec.make_expert()
    for strategy in expert.strategies:
        assert all(run_episode(env, expert, seed, strategy)[2] for seed in range(4)), strategy
    direct, *_ = run_episode(env, expert, 0, "direct")
    arc, *_ = run_episode(env, expert, 0, "arc")
    assert arc[:, 2].max() > direct[:, 2].max() + 0.05
    env.close()


def test_pixels_mode():
    env = TASKS[PICK].make_env(obs_type="pixels_agent_pos", image_size=48, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
    except RuntimeError as e:  # no GL backend on this machine
        pytest.skip(f"MuJoCo offscreen rendering unavailable: {e}")
    img = obs["pixels"]["front"]
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    assert img.std() > 10  # a real picture, not a blank buffer
    assert env.observation_space.contains(obs)
    obs2, *_ = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
    assert obs2["pixels"]["front"].shape == (48, 48, 3)
    assert obs2["agent_pos"].shape == (28,)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    # determinism of images too
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a["pixels"]["front"], b["pixels"]["front"])
    env.close()
    assert TASKS[PICK].make_env().render() is None  # no render_mode: nothing rendered


def test_rendering_leaves_the_physics_unchanged():
    """Fetch's render callback runs mj_forward; rendered on the live data it shifted the next mocap step
    (mm-level drift within an episode), so a camera or a video changed the dynamics. Same seed and actions:
    a state env, a pixel env and a state env rendered every step follow the same trajectory to the bit."""
    spec = TASKS[PICK]
    plain = spec.make_env()
    pixels = spec.make_env(obs_type="pixels_agent_pos", image_size=32, render_mode="rgb_array")
    video = spec.make_env(render_mode="rgb_array", render_size=32)
    try:
        pixels.reset(seed=5)
    except RuntimeError as e:  # no GL backend on this machine
        pytest.skip(f"MuJoCo offscreen rendering unavailable: {e}")
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(np.float32)
    trajectories, frames = [], []
    for env, render in ((plain, False), (pixels, False), (video, True)):
        obs, _ = env.reset(seed=5)
        states = [obs["agent_pos"]]
        for a in actions:
            obs, *_ = env.step(a)
            states.append(obs["agent_pos"])
            if render:
                frames.append(env.render())
        trajectories.append(np.stack(states))
        env.close()
    assert np.abs(trajectories[0][-1] - trajectories[0][0]).max() > 0.01  # the random actions moved the arm
    np.testing.assert_array_equal(trajectories[0], trajectories[1])
    np.testing.assert_array_equal(trajectories[0], trajectories[2])
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 0  # the video shows the motion
