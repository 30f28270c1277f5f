"""ManiSkill3 suite: env wrapper conventions and the scripted experts (CPU physics, needs Vulkan)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import path_distance

pytest.importorskip("mani_skill")
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

import lerobot_dmpo.envs.maniskill as ms_suite  # noqa: E402  (registers the tasks)
from lerobot_dmpo.envs.maniskill_experts import ms_env  # noqa: E402
from lerobot_dmpo.envs.tasks import TASKS  # noqa: E402

TASK_NAMES = ["PickCube-v1", "StackCube-v1", "PegInsertionSide-v1"]
EXPECTED = {  # name -> (state_dim, action_dim, cameras)
    "PickCube-v1": (42, 4, ("base_camera",)),
    "StackCube-v1": (48, 4, ("base_camera", "hand_camera")),
    "PegInsertionSide-v1": (43, 7, ("base_camera", "hand_camera")),
}


def _make_env_or_skip(name, **kw):
    try:
        return TASKS[name].make_env(**kw)
    except RuntimeError as e:  # no Vulkan device on this machine
        pytest.skip(f"ManiSkill cannot start here: {e}")


@pytest.fixture(scope="module", params=TASK_NAMES)
def task_env(request):
    env = _make_env_or_skip(request.param)
    yield request.param, env
    env.close()


def run_episode(env, expert, seed, strategy=None, rng_seed=0, max_steps=None):
    """Roll the expert out; returns (success, strategy, TCP positions (T, 3), actions, states)."""
    obs, _ = env.reset(seed=seed)
    strategy = expert.reset(env, np.random.default_rng(rng_seed), strategy=strategy)
    tcp, actions, states = [], [], [obs["agent_pos"]]
    info = {"is_success": False}
    for _ in range(max_steps or env._max_episode_steps):
        tcp.append(ms_env(env).agent.tcp.pose.p.numpy()[0].copy())
        a = expert.act(env, obs)
        actions.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        states.append(obs["agent_pos"])
        if terminated or truncated:
            break
    return bool(info["is_success"]), strategy, np.array(tcp), np.array(actions), np.array(states)


# ----------------------------------------------------------------------------- registry / import


def test_tasks_registered_with_expected_specs():
    for name in TASK_NAMES:
        spec = TASKS[name]
        assert spec.suite == "maniskill"
        assert (spec.state_dim, spec.action_dim, spec.cameras) == EXPECTED[name]
        assert spec.fps == 20 and spec.max_episode_steps >= 100 and spec.description
        assert len(spec.make_expert().strategies) >= 2


def test_import_does_not_load_simulator():
    code = (
        "import sys, lerobot_dmpo.envs.maniskill as m; "
        "bad = [k for k in ('mani_skill', 'sapien') if k in sys.modules]; "
        "assert not bad, bad; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


# ----------------------------------------------------------------------------- wrapper conventions


def test_obs_and_spaces_match_taskspec(task_env):
    name, env = task_env
    spec = TASKS[name]
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agent_pos"}
    assert obs["agent_pos"].dtype == np.float32 and obs["agent_pos"].shape == (spec.state_dim,)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (spec.action_dim,) and env.action_space.dtype == np.float32
    assert env._max_episode_steps == spec.max_episode_steps
    assert env.task_description == spec.description
    assert env.metadata["render_fps"] == spec.fps
    obs, reward, terminated, truncated, info = env.step(np.zeros(spec.action_dim, np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    assert isinstance(info["is_success"], bool) and not info["is_success"]


def test_bad_actions_raise_and_out_of_range_is_clipped(task_env):
    name, env = task_env
    dim = TASKS[name].action_dim
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"\({dim},\)"):
        env.step(np.zeros(dim + 1, np.float32))
    with pytest.raises(ValueError, match=rf"\({dim},\)"):
        env.step(np.zeros((1, dim), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(dim, np.nan, np.float32))
    obs, *_ = env.step(np.full(dim, 5.0))  # clipped to 1, not an error
    assert np.all(np.isfinite(obs["agent_pos"]))


def test_seeded_reset_reproduces_episode_and_keeps_torch_rng():
    env = _make_env_or_skip("PickCube-v1")
    expert = TASKS["PickCube-v1"].make_expert()
    first = run_episode(env, expert, seed=3, rng_seed=7, max_steps=30)
    other = run_episode(env, expert, seed=4, rng_seed=7, max_steps=40)
    assert other[4][-1][18] == 1.0  # agent_pos[18] is PickCube's is_grasped: ends holding the cube
    again = run_episode(env, expert, seed=3, rng_seed=7, max_steps=30)
    # bitwise equal, including the first observation (no stale contacts from the previous episode)
    assert np.array_equal(first[4], again[4]) and np.array_equal(first[3], again[3])
    assert not np.allclose(first[4][0], other[4][0])  # another seed, another scene
    # ManiSkill reseeds torch inside reset; the wrapper must not leak that into the caller's RNG
    torch.manual_seed(123)
    x = torch.rand(3)
    torch.manual_seed(123)
    env.reset(seed=0)
    assert torch.equal(x, torch.rand(3))
    env.close()


def test_truncation_at_max_episode_steps():
    env = _make_env_or_skip("PickCube-v1", max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4, np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True] and env._max_episode_steps == 3
    env.close()


def test_pixels_obs_and_render():
    spec = TASKS["PickCube-v1"]
    env = _make_env_or_skip(
        "PickCube-v1", obs_type="pixels_agent_pos", image_size=48, render_mode="rgb_array"
    )
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "pixels"} and set(obs["pixels"]) == set(spec.cameras)
    img = obs["pixels"]["base_camera"]
    assert img.dtype == np.uint8 and img.shape == (48, 48, 3) and img.std() > 5
    assert env.observation_space.contains(obs)
    state_env = _make_env_or_skip("PickCube-v1")
    assert np.array_equal(state_env.reset(seed=0)[0]["agent_pos"], obs["agent_pos"])  # same state vector
    obs, *_ = env.step(np.zeros(4, np.float32))
    assert obs["pixels"]["base_camera"].shape == (48, 48, 3)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 5
    with pytest.raises(RuntimeError, match="render_mode"):
        state_env.render()
    env.close()
    state_env.close()


def test_bad_construction_arguments():
    with pytest.raises(ValueError, match="PickCube-v1"):
        ms_suite.ManiSkillEnv("PickCub-v1")
    with pytest.raises(ValueError, match="obs_type"):
        TASKS["PickCube-v1"].make_env(obs_type="rgb")
    with pytest.raises(ValueError, match="strategy"):
        TASKS["PickCube-v1"].make_expert().reset(None, np.random.default_rng(0), strategy="up")


# ----------------------------------------------------------------------------- experts

SUCCESS_SEEDS = {"PickCube-v1": [0, 1, 2], "StackCube-v1": [0, 1, 2], "PegInsertionSide-v1": [0, 1]}


def test_expert_succeeds_and_strategies_differ(task_env):
    """Per scene seed: strategy A, strategy B, and A again with other via-point randomness.

    Success: at least 80% of all these episodes (measured: 100%, see the slow test).
    Multimodality: the TCP paths of the two strategies in the same scene are on average more than
    twice as far apart as two paths of the same strategy with different per-episode randomness.
    """
    name, env = task_env
    expert = TASKS[name].make_expert()
    a, b = expert.strategies[:2]
    successes, cross, within = [], [], []
    for seed in SUCCESS_SEEDS[name]:
        ok_a, _, tcp_a, *_ = run_episode(env, expert, seed, a, rng_seed=seed)
        ok_b, _, tcp_b, *_ = run_episode(env, expert, seed, b, rng_seed=seed)
        ok_a2, _, tcp_a2, *_ = run_episode(env, expert, seed, a, rng_seed=seed + 100)
        successes += [ok_a, ok_b, ok_a2]
        cross.append(path_distance(tcp_a, tcp_b))
        within.append(path_distance(tcp_a, tcp_a2))
    rate = np.mean(successes)
    assert rate >= 0.8, f"{name}: expert success {rate:.2f} ({successes})"
    assert np.mean(cross) > 2 * np.mean(within), f"{name}: cross {cross} vs within {within}"
    assert min(cross) > 0.03, f"{name}: strategies too similar: {cross}"


def test_strategy_is_drawn_at_random():
    expert = TASKS["PickCube-v1"].make_expert()
    env = _make_env_or_skip("PickCube-v1")
    env.reset(seed=0)
    drawn = {expert.reset(env, np.random.default_rng(s)) for s in range(20)}
    assert drawn == set(expert.strategies)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_success_rate_per_strategy(name):
    """10 seeded episodes per strategy (and 10 more with action noise 0.05 on PickCube/StackCube)."""
    env = _make_env_or_skip(name)
    expert = TASKS[name].make_expert()
    for strategy in expert.strategies:
        wins = [run_episode(env, expert, 1000 + s, strategy, rng_seed=s)[0] for s in range(10)]
        assert sum(wins) >= 8, f"{name}/{strategy}: {sum(wins)}/10"
    if name != "PegInsertionSide-v1":
        noisy = type(expert)(action_noise=0.05)
        wins = [run_episode(env, noisy, 2000 + s, rng_seed=s)[0] for s in range(10)]
        assert sum(wins) >= 8, f"{name} with action noise: {sum(wins)}/10"
    env.close()
