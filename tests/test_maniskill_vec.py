"""ManiSkill's vectorised simulation as one batched TorchRL env (the GPU path of dmpo-finetune).

On this CPU machine ManiSkill simulates one env per process, so the batched wrapper is checked
with ``physx_cpu`` and ``num_envs=1`` against the non-vectorised wrapper the rest of the package
uses (same observations, rewards and episode ends for the same seed and actions). The GPU test
(``physx_cuda``, many envs in one process) runs where a CUDA GPU is present and is skipped otherwise.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_ext.actors import DMPOActor
from torchrl_ext.envs import make_dmpo_env, task_env_factory
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)
TASK = "PickCube-v1"


def _vec_env(**kw):
    from torchrl_ext.maniskill_vec import ManiSkillVecEnv

    try:
        return ManiSkillVecEnv(TASK, **kw)
    except RuntimeError as e:  # no Vulkan device
        if "cuda" in str(e).lower():
            raise
        pytest.skip(f"ManiSkill cannot start here: {e}")


def test_cpu_backend_matches_the_single_env_wrapper():
    vec = _vec_env(num_envs=1, sim_backend="physx_cpu", max_episode_steps=25)
    check_env_specs(vec)
    single = task_env_factory(TASK, max_episode_steps=25)()
    gen = torch.Generator().manual_seed(0)
    actions = torch.rand(30, 4, generator=gen) * 2 - 1
    for env in (vec, single):
        env.set_seed(123)
    td_v, td_s = vec.reset(), single.reset()
    assert td_v["observation.state"].shape == (1, 42)
    torch.testing.assert_close(td_v["observation.state"][0], td_s["observation.state"], rtol=0, atol=1e-6)
    ends = 0
    for a in actions:
        td_v = vec.step(td_v.set("action", a[None].clone()))["next"]
        td_s = single.step(td_s.set("action", a.clone()))["next"]
        for key in ("observation.state", "reward", "done", "terminated", "truncated", "is_success", "elapsed_steps"):
            torch.testing.assert_close(td_v[key][0], td_s[key], rtol=0, atol=1e-5, msg=key)
        if bool(td_s["done"]):
            ends += 1
            td_v, td_s = vec.reset(), single.reset()
    assert ends == 1  # the 25-step time limit ended the first episode, both wrappers agree on when
    vec.close()
    single.close()


def test_partial_reset_mask_and_refusals():
    vec = _vec_env(num_envs=1, sim_backend="physx_cpu", max_episode_steps=5)
    vec.set_seed(0)
    td = vec.reset()
    for _ in range(3):
        td = vec.step(td.set("action", torch.zeros(1, 4)))["next"]
    assert int(td["elapsed_steps"]) == 3
    # as a collector calls it: the current state plus the mask of the sub-envs to reset
    kept = vec.reset(td.clone().set("_reset", torch.zeros(1, 1, dtype=torch.bool)))
    assert int(kept["elapsed_steps"]) == 3  # a False mask resets nothing
    torch.testing.assert_close(kept["observation.state"], td["observation.state"])
    fresh = vec.reset(td.clone().set("_reset", torch.ones(1, 1, dtype=torch.bool)))
    assert int(fresh["elapsed_steps"]) == 0
    with pytest.raises(ValueError, match="NaN"):
        vec.step(fresh.set("action", torch.full((1, 4), float("nan"))))
    vec.close()
    from torchrl_ext.maniskill_vec import ManiSkillVecEnv

    with pytest.raises(ValueError, match="one env per process"):
        ManiSkillVecEnv(TASK, num_envs=4, sim_backend="physx_cpu")
    with pytest.raises(ValueError, match="sim_backend"):
        ManiSkillVecEnv(TASK, sim_backend="warp")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="needs a CUDA GPU"):
            ManiSkillVecEnv(TASK, num_envs=4, sim_backend="physx_cuda")


def test_dmpo_env_stack_runs_on_the_batched_env():
    pol, pre, post = tiny_dmpo_policy(42, 4, horizon=4, n_action_steps=2)
    actor = DMPOActor(pol, preprocessor=pre, postprocessor=post)
    env = make_dmpo_env(lambda: _vec_env(num_envs=1, sim_backend="physx_cpu", max_episode_steps=6), actor)
    check_env_specs(env)
    env.set_seed(0)
    ro = env.rollout(5, actor, break_when_any_done=False)
    assert ro.batch_size == (1, 5)
    done = ro["next", "done"].squeeze(-1)[0]
    assert done.tolist() == [False, False, True, False, False]  # 6 env steps = 3 chunks of 2, then a reset
    env.close()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="physx_cuda needs a CUDA GPU (none on this machine)")
def test_gpu_backend_many_envs_in_one_process():
    vec = _vec_env(num_envs=16, sim_backend="physx_cuda", max_episode_steps=10)
    check_env_specs(vec)
    pol, pre, post = tiny_dmpo_policy(42, 4, horizon=4, n_action_steps=2)
    actor = DMPOActor(pol, preprocessor=pre, postprocessor=post).to(vec.device)
    env = make_dmpo_env(lambda: vec, actor, device=str(vec.device))
    env.set_seed(0)
    ro = env.rollout(12, actor, break_when_any_done=False)
    assert ro.batch_size == (16, 12)
    assert ro["next", "done"].squeeze(-1)[:, 4].all()  # 10 env steps = 5 chunks for every sub-env
    assert torch.isfinite(ro["next", "reward"]).all()
    env.close()


def test_finetune_sim_backend_options_are_validated():
    from torchrl_ext.finetune import FinetuneConfig, gpu_sim_factory

    with pytest.raises(ValueError, match="sim_backend"):
        FinetuneConfig(sim_backend="gpu")
    with pytest.raises(ValueError, match="collector=single"):
        FinetuneConfig(sim_backend="physx_cuda", collector="multi_sync")
    with pytest.raises(ValueError, match="gaussian"):
        FinetuneConfig(sim_backend="physx_cuda", algo="gaussian")
    pol, pre, post = tiny_dmpo_policy(10, 4)
    actor = DMPOActor(pol, preprocessor=pre, postprocessor=post)
    with pytest.raises(ValueError, match="needs a ManiSkill task"):
        gpu_sim_factory(FinetuneConfig(task="FetchReach-v4", sim_backend="physx_cuda"), actor)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="physx_cuda needs a CUDA GPU (none on this machine)")
def test_dmpo_finetune_on_the_gpu_simulation(tmp_path):
    from torchrl_ext.finetune import FinetuneConfig, run

    ckpt = tmp_path / "bc" / "pretrained_model"
    for obj in tiny_dmpo_policy(42, 4, horizon=4, n_action_steps=2):
        obj.save_pretrained(ckpt)
    summary = run(FinetuneConfig(checkpoint=str(ckpt), task=TASK, sim_backend="physx_cuda", device="cuda",
                                 num_envs=32, env_steps_per_batch=1024, total_env_steps=2048, eval_episodes=2,
                                 output_dir=str(tmp_path / "ppo"), progress=False))
    assert summary["env_steps"] >= 2048 and summary["iteration"] >= 2
