"""``lerobot-eval --env.type=maniskill|gymnasium_robotics`` on freshly trained tiny ``dmpo`` checkpoints.

Real pipeline: expert data from ``record_dataset``, the real ``lerobot-train`` and ``lerobot-eval``
console scripts as subprocesses. Checkpoints are made once per module.
"""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_ENV, VENV_BIN, run_cli

from lerobot_dmpo.envs.configs import FeatureMismatchError, GymRoboticsEnvConfig, ManiSkillEnvConfig
from lerobot_dmpo.envs.record import record_dataset

pytestmark = pytest.mark.integration


def _train(data_root: Path, out: Path, extra: tuple[str, ...] = ()) -> Path:
    run_cli([
        "lerobot-train", "--policy.type=dmpo", "--policy.hidden_dim=64", "--policy.num_blocks=1",
        "--policy.state_embed_dim=32", "--policy.time_embed_dim=16", "--policy.scheduler_warmup_steps=5",
        "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{data_root.name}", f"--dataset.root={data_root}", f"--output_dir={out}",
        "--steps=20", "--batch_size=16", "--save_freq=20", "--log_freq=10", "--env_eval_freq=0",
        "--num_workers=0", "--trackio.enable=false", "--seed=0", *extra,
    ], timeout=600)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "config.json").is_file()
    return ckpt


def _eval(ckpt: Path, out: Path, env_args: list[str], batch_size: int = 1) -> dict:
    proc = run_cli([
        "lerobot-eval", f"--policy.path={ckpt}", *env_args, "--eval.n_episodes=2",
        f"--eval.batch_size={batch_size}", "--policy.device=cpu", f"--output_dir={out}", "--seed=0",
    ], timeout=600)
    assert "pc_success" in proc.stdout + proc.stderr  # printed by lerobot-eval
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0
    assert np.isfinite(overall["avg_sum_reward"])
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    return info


@pytest.fixture(scope="module")
def fetch_ckpt(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("fetch")
    # the sparse success reward lets dmpo-qlearn train on the same recording (BC ignores rewards)
    record_dataset("FetchPickAndPlace-v4", tmp / "fetch", 4, seed=0, reward="sparse", progress=False)
    return _train(tmp / "fetch", tmp / "train")


@pytest.fixture(scope="module")
def fetch_qlearn_ckpt(fetch_ckpt) -> Path:
    """``dmpo-qlearn`` (offline then a little online) from the BC checkpoint: a checkpoint with critics."""
    from torchrl_ext.qlearn import QLearnConfig, run

    data = fetch_ckpt.parents[3] / "fetch"
    summary = run(QLearnConfig(
        checkpoint=str(fetch_ckpt), dataset_root=str(data), task="FetchPickAndPlace-v4",
        output_dir=str(fetch_ckpt.parents[3] / "qlearn"), offline_steps=10, online_env_steps=16, num_envs=2,
        env_steps_per_batch=8, batch_size=16, num_candidates=3, critic_hidden_dims=[16, 16], critic_warmup_steps=2,
        eval_every=0, eval_episodes=1, save_every=0, progress=False))
    return Path(summary["checkpoint"])


@pytest.fixture(scope="module")
def pick_ckpt(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("pick")
    record_dataset("PickCube-v1", tmp / "pick", 3, seed=0, progress=False)
    return _train(tmp / "pick", tmp / "train")


def test_eval_maniskill_pickcube(pick_ckpt, tmp_path):
    info = _eval(pick_ckpt, tmp_path / "eval", [
        "--env.type=maniskill", "--env.task=PickCube-v1", "--env.episode_length=20", "--env.render_size=64",
    ])
    videos = info["overall"]["video_paths"]
    assert len(videos) == 2 and all(Path(v).stat().st_size > 0 for v in videos)


def test_eval_gymnasium_robotics_fetch_acts_best_of_k_with_the_critics_of_dmpo_qlearn(fetch_qlearn_ckpt, tmp_path):
    """A ``dmpo-qlearn`` checkpoint (critics inside, ``num_action_candidates`` = K) loads and runs in
    ``lerobot-eval`` as is; the policy it loads ranks K candidates with the trained critics."""
    import torch

    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    cfg = json.loads((fetch_qlearn_ckpt / "config.json").read_text())
    assert cfg["num_critics"] == 2 and cfg["num_action_candidates"] == 3
    policy = DMPOPolicy.from_pretrained(fetch_qlearn_ckpt).eval()
    state = torch.load(fetch_qlearn_ckpt.parent / "training_state.pt", weights_only=True)
    trained = state["loss"]["qvalue_network_params.module.mlp.0.weight"]
    assert all(torch.equal(net.mlp[0].weight, trained[j]) for j, net in enumerate(policy.critic.nets))
    # batch of 2 sub-envs: exercises SAME_STEP autoreset + FreezeAfterEpisodeEnd in the vector env
    info = _eval(fetch_qlearn_ckpt, tmp_path / "eval", [
        "--env.type=gymnasium_robotics", "--env.task=FetchPickAndPlace-v4", "--env.episode_length=25",
    ], batch_size=2)
    assert len(info["overall"]["video_paths"]) == 2


@pytest.mark.slow  # a third tiny checkpoint (~40 s on a busy 2-core machine)
def test_diffusion_generator_trains_and_evaluates_through_the_clis(tmp_path):
    """``lerobot-train --policy.generator=diffusion`` then ``lerobot-eval`` with the generator's default
    sampling (DDPM-10, no flag) and DDIM-20."""
    record_dataset("FetchPickAndPlace-v4", tmp_path / "fetch", 2, seed=0, progress=False)
    ckpt = _train(tmp_path / "fetch", tmp_path / "train", (
        "--policy.generator=diffusion", "--policy.diffusion_train_steps=20"))
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["generator"] == "diffusion" and cfg["num_inference_steps"] == 10 and cfg["diffusion_sampler"] == "ddpm"
    env = ["--env.type=gymnasium_robotics", "--env.task=FetchPickAndPlace-v4", "--env.episode_length=10"]
    _eval(ckpt, tmp_path / "eval_default", env)
    _eval(ckpt, tmp_path / "eval_ddim", [*env, "--policy.diffusion_sampler=ddim", "--policy.num_inference_steps=20"])


def test_eval_with_camera_images(tmp_path):
    """A policy trained on recorded images evaluates on the env's images as is (same keys and shapes)."""
    record_dataset("FetchPickAndPlace-v4", tmp_path / "fetch_px", 2, seed=0, obs_type="pixels_agent_pos",
                   image_size=32, progress=False)
    ckpt = _train(tmp_path / "fetch_px", tmp_path / "train", ("--policy.vit_width=32", "--policy.vit_heads=2",
                                                                "--policy.image_embed_dim=32"))
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["input_features"]["observation.images.front"]["shape"] == [3, 32, 32]
    _eval(ckpt, tmp_path / "eval", [
        "--env.type=gymnasium_robotics", "--env.task=FetchPickAndPlace-v4", "--env.obs_type=pixels_agent_pos",
        "--env.image_size=32", "--env.episode_length=15",
    ])
    # another image size passes LeRobot's own checkpoint check (it compares channels only) and is stopped by
    # the checkpoint's input-check step on the first observation, with the flag to change
    proc = subprocess.run([
        str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=gymnasium_robotics",
        "--env.task=FetchPickAndPlace-v4", "--env.obs_type=pixels_agent_pos", "--env.image_size=48",
        "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval48'}",
    ], env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "FeatureMismatchError" in proc.stderr, proc.stderr[-3000:]
    assert "`observation.images.front`: the policy expects shape (3, 32, 32), the env gives (3, 48, 48)" in proc.stderr
    assert "--env.image_size=32" in proc.stderr


def test_mismatched_policy_fails_early_with_a_clear_error(fetch_ckpt, tmp_path):
    cmd = [str(VENV_BIN / "lerobot-eval"), f"--policy.path={fetch_ckpt}", "--env.type=maniskill",
           "--env.task=PickCube-v1", "--eval.n_episodes=2", "--eval.batch_size=1", "--policy.device=cpu",
           f"--output_dir={tmp_path / 'eval'}"]
    proc = subprocess.run(cmd, env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    err = proc.stderr
    # LeRobot 0.7's own checkpoint check (keys, vector shapes, action size) stops it before the policy loads
    assert "observation.state" in err and "(28,)" in err and "(42,)" in err, err[-3000:]
    assert "size mismatch" not in err and "must match the size" not in err  # not a crash deep inside


def test_damaged_checkpoint_config_is_one_line_naming_the_file(fetch_ckpt, tmp_path):
    """A copied checkpoint whose config.json was cut short: lerobot-eval stops before LeRobot's loader (a
    traceback through draccus that names no file) with one line naming the file."""
    ckpt = tmp_path / "pretrained_model"
    shutil.copytree(fetch_ckpt, ckpt)
    text = (ckpt / "config.json").read_text()
    (ckpt / "config.json").write_text(text[: len(text) // 2])
    proc = subprocess.run([
        str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=gymnasium_robotics",
        "--env.task=FetchPickAndPlace-v4", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
        f"--output_dir={tmp_path / 'eval'}",
    ], env=TEST_ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"lerobot-eval: error: {ckpt / 'config.json'} is not valid JSON (") and \
        "the checkpoint is damaged" in last, proc.stderr[-3000:]
    assert not (tmp_path / "eval").exists()


def test_policy_path_checked_when_the_env_config_is_parsed(tmp_path, monkeypatch):
    """The check runs where LeRobot's CLIs parse ``--env.*`` (before ``--policy.path`` is loaded); without
    ``--policy.path`` (in-process use) or for a Hub id it does nothing."""
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--policy.path={tmp_path}", "--env.type=gymnasium_robotics"])
    with pytest.raises(SystemExit, match=rf"^lerobot-eval: error: {tmp_path} has no config.json"):
        GymRoboticsEnvConfig(task="FetchReach-v4")
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(SystemExit, match=r"config.json is not a JSON object"):
        GymRoboticsEnvConfig(task="FetchReach-v4")
    (tmp_path / "config.json").write_text('{"type": "dmpo"}')
    assert GymRoboticsEnvConfig(task="FetchReach-v4").task == "FetchReach-v4"
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", "--policy.path=someone/some_policy"])
    assert GymRoboticsEnvConfig(task="FetchReach-v4").task == "FetchReach-v4"
    monkeypatch.setattr(sys, "argv", ["pytest"])
    assert GymRoboticsEnvConfig(task="FetchReach-v4").task == "FetchReach-v4"


# ---------------------------------------------------------------------------------------------
# In-process checks of the env configs (cheap: no simulator is built unless stated)


@pytest.fixture()
def fetch_policy_cfg(fetch_ckpt):
    from lerobot.configs import PreTrainedConfig

    return PreTrainedConfig.from_pretrained(fetch_ckpt)


def _with_inputs(policy_cfg, **extra):
    from lerobot.configs import FeatureType, PolicyFeature

    cfg = copy.deepcopy(policy_cfg)
    for key, shape in extra.items():
        key = key.replace("__", ".")
        if key == "action":
            cfg.output_features["action"] = PolicyFeature(type=FeatureType.ACTION, shape=shape)
        else:
            cfg.input_features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
    return cfg


def test_feature_check_messages(fetch_policy_cfg):
    env = GymRoboticsEnvConfig(task="FetchPickAndPlace-v4")
    env.check_policy_features(fetch_policy_cfg)  # the policy's own task: fine

    want_cam = _with_inputs(fetch_policy_cfg, observation__images__front=(3, 64, 64))
    with pytest.raises(FeatureMismatchError, match=r"`observation.images.front`: the policy expects shape "
                                                   r"\(3, 64, 64\), the env does not provide it.*"
                                                   r"--env.obs_type=pixels_agent_pos --env.image_size=64"):
        env.check_policy_features(want_cam)
    small = GymRoboticsEnvConfig(task="FetchPickAndPlace-v4", obs_type="pixels_agent_pos", image_size=32)
    with pytest.raises(FeatureMismatchError, match=r"expects shape \(3, 64, 64\), the env gives \(3, 32, 32\)"
                                                   r".*--env.image_size=64"):
        small.check_policy_features(want_cam)
    GymRoboticsEnvConfig(task="FetchPickAndPlace-v4", obs_type="pixels_agent_pos").check_policy_features(want_cam)

    other_cam = _with_inputs(fetch_policy_cfg, observation__images__top=(3, 64, 64))
    px = GymRoboticsEnvConfig(task="FetchPickAndPlace-v4", obs_type="pixels_agent_pos")
    with pytest.raises(FeatureMismatchError, match=r"none named `top`.*--rename_map"):
        px.check_policy_features(other_cam)
    px.check_policy_features(other_cam, rename_map={"observation.images.front": "observation.images.top"})

    with pytest.raises(FeatureMismatchError, match=r"`action`: the policy expects shape \(7,\), the env gives \(4,\)"):
        env.check_policy_features(_with_inputs(fetch_policy_cfg, action=(7,)))


def test_input_check_is_a_processor_step_of_the_checkpoint(fetch_ckpt):
    """The check travels with the checkpoint's preprocessor (no call-stack lookup): it stops a wrong
    observation before the normaliser, whatever env or caller feeds it."""
    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(fetch_ckpt)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(fetch_ckpt))
    assert any(type(s).__name__ == "DMPOInputCheckStep" for s in pre.steps)
    pre({"observation.state": torch.zeros(28)})  # the policy's own layout: fine
    with pytest.raises(FeatureMismatchError, match=r"`observation.state`: the policy expects shape \(28,\), the env "
                                                   r"gives \(42,\).*FetchPickAndPlace-v4"):
        pre({"observation.state": torch.zeros(42)})
    with pytest.raises(FeatureMismatchError, match=r"`observation.state`.*does not have it.*provides "
                                                   r"\['observation.environment_state'\]"):
        pre({"observation.environment_state": torch.zeros(28)})
    # the env configs' own check (for any policy, before an env is built) still works on request
    with pytest.raises(FeatureMismatchError, match=r"\(28,\).*\(42,\)"):
        ManiSkillEnvConfig(task="PickCube-v1").check_policy_features(cfg)


def test_env_config_contract():
    from lerobot.envs.factory import make_env_config
    from lerobot.envs.utils import env_to_policy_features

    with pytest.raises(ValueError, match=r"unknown task 'PickCube-v1' in suite 'gymnasium_robotics'; known tasks: "
                                         r".*FetchPickAndPlace-v4"):
        make_env_config("gymnasium_robotics", task="PickCube-v1")
    with pytest.raises(ValueError, match="obs_type"):
        make_env_config("maniskill", obs_type="rgb")

    ms = make_env_config("maniskill", task="PickCube-v1", obs_type="pixels_agent_pos", image_size=48)
    assert ms.fps == 20 and ms.gym_kwargs["max_episode_steps"] is None
    assert {k: tuple(v.shape) for k, v in env_to_policy_features(ms).items()} == {
        "action": (4,), "observation.state": (42,), "observation.images.base_camera": (3, 48, 48),
    }

    from lerobot.envs import make_env

    cfg = GymRoboticsEnvConfig(task="FetchPickAndPlace-v4", episode_length=7, render_mode=None)
    vec = make_env(cfg, n_envs=2)["FetchPickAndPlace-v4"][0]  # LeRobot 0.7 builds it from sim_settings()
    try:
        assert list(vec.call("_max_episode_steps")) == [7, 7]
        obs, _ = vec.reset(seed=[0, 1])
        assert vec.call("task_description")[0].startswith("Pick up the block")
        assert obs["observation.state"].shape == (2, 28)
        assert obs["observation.images.video"].shape == (2, 16, 16, 3)  # render_mode=None: placeholder frames
        for _ in range(7):
            obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 4), np.float32))
        assert truncated.all() and info["is_success"].shape == (2,)
        obs, reward, *_ = vec.step(np.zeros((2, 4), np.float32))  # finished envs stay finished
        assert (reward == 0).all()
        assert vec.render()[0].shape == (16, 16, 3)
    finally:
        vec.close()
    # --env.state_as_env_state=true: the state is also observation.environment_state (LeRobot's diffusion)
    cfg = GymRoboticsEnvConfig(task="FetchReach-v4", episode_length=3, render_mode=None, state_as_env_state=True)
    assert env_to_policy_features(cfg)["observation.environment_state"].shape == (13,)
    vec = make_env(cfg, n_envs=1)["FetchReach-v4"][0]
    try:
        obs, _ = vec.reset(seed=[0])
        np.testing.assert_array_equal(obs["observation.environment_state"], obs["observation.state"])
    finally:
        vec.close()
