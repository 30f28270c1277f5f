"""``ManiSkillVecEnv`` on ManiSkill's GPU simulation (``physx_cuda``), beside the CPU env: run where a
CUDA GPU is present (``make gpu-check`` runs this file), skipped elsewhere.

What is compared with the CPU env is what both must share: keys, shapes, dtypes and bounds of every
spec, the episode conventions (time limit, done = terminated | truncated) and the reward's range. Values
are not compared: GPU and CPU PhysX are different solvers and ManiSkill draws the initial scene with the
simulation device's RNG, so the same seed gives different scenes on the two backends. Partial resets
and seeding are checked on the GPU env alone, value for value.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_ext.envs import task_env_factory

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="physx_cuda needs a CUDA GPU (none on this machine)")
TASK = "PickCube-v1"


def _gpu_env(num_envs: int, max_episode_steps: int):
    from torchrl_ext.maniskill_vec import ManiSkillVecEnv

    return ManiSkillVecEnv(TASK, num_envs=num_envs, sim_backend="physx_cuda", max_episode_steps=max_episode_steps)


def test_gpu_env_has_the_cpu_envs_specs_and_episode_conventions():
    gpu = _gpu_env(8, max_episode_steps=6)
    cpu = task_env_factory(TASK, max_episode_steps=6)()
    check_env_specs(gpu)
    assert gpu.device.type == "cuda"
    for name in ("observation_spec", "action_spec", "reward_spec", "done_spec"):
        g, c = getattr(gpu, name), getattr(cpu, name)
        g_leaves = dict(g.items(True, True)) if hasattr(g, "items") else {"": g}
        c_leaves = dict(c.items(True, True)) if hasattr(c, "items") else {"": c}
        assert set(g_leaves) == set(c_leaves), name
        for key, spec in g_leaves.items():
            ref = c_leaves[key]
            assert spec.shape == (8, *ref.shape) and spec.dtype == ref.dtype, (name, key, spec, ref)
    torch.testing.assert_close(gpu.action_spec.low[0].cpu(), cpu.action_spec.low.cpu())
    torch.testing.assert_close(gpu.action_spec.high[0].cpu(), cpu.action_spec.high.cpu())

    gen = torch.Generator().manual_seed(0)
    for env, n in ((gpu, 8), (cpu, None)):
        env.set_seed(0)
        td = env.reset()
        for t in range(6):
            a = torch.rand(*((n,) if n else ()), 4, generator=gen) * 2 - 1
            td = env.step(td.set("action", a.to(env.device)))["next"]
            r = td["reward"]
            assert torch.isfinite(r).all() and (r >= 0).all() and (r <= 1 + 1e-5).all()  # normalized_dense
            assert (td["done"] == (td["terminated"] | td["truncated"])).all()
            assert (td["elapsed_steps"] == t + 1).all()
            if t < 5:
                assert not td["truncated"].any()
        assert (td["done"]).all()  # the 6-step time limit (or success) ended every episode
    gpu.close()
    cpu.close()


def test_gpu_partial_reset_resets_only_the_masked_envs_and_seeding_repeats():
    env = _gpu_env(4, max_episode_steps=50)
    env.set_seed(7)
    first = env.reset()
    env.set_seed(7)
    again = env.reset()
    torch.testing.assert_close(first["observation.state"], again["observation.state"])  # seeded full reset repeats
    td = again
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        td = env.step(td.set("action", (torch.rand(4, 4, generator=gen) * 2 - 1).to(env.device)))["next"]
    assert td["elapsed_steps"].flatten().tolist() == [3, 3, 3, 3]
    before = td["observation.state"].clone()
    mask = torch.tensor([True, False, True, False], device=env.device).reshape(4, 1)
    after = env.reset(td.clone().set("_reset", mask))
    assert after["elapsed_steps"].flatten().tolist() == [0, 3, 0, 3]
    torch.testing.assert_close(after["observation.state"][1::2], before[1::2], rtol=0, atol=1e-5)  # untouched
    moved = (after["observation.state"][0::2] - before[0::2]).abs().amax(-1)
    assert (moved > 1e-4).all(), moved  # the reset sub-envs start a new episode
    nothing = env.reset(after.clone().set("_reset", torch.zeros(4, 1, dtype=torch.bool, device=env.device)))
    torch.testing.assert_close(nothing["observation.state"], after["observation.state"])
    td = env.step(nothing.set("action", torch.zeros(4, 4, device=env.device)))["next"]
    assert td["elapsed_steps"].flatten().tolist() == [1, 4, 1, 4]
    env.close()


def test_torchrl_collector_resets_finished_gpu_envs_on_its_own():
    """A TorchRL collector over the GPU env: sub-envs whose time limits end are reset through the
    ``_reset`` mask, the others keep going (different limits by starting them at different times)."""
    from torchrl.collectors import Collector

    env = _gpu_env(16, max_episode_steps=5)
    env.set_seed(0)

    def policy(td):
        return td.set("action", torch.zeros(*td.batch_size, 4, device=env.device))

    collector = Collector(env, policy, frames_per_batch=16 * 12, total_frames=16 * 12, device=env.device)
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (16, 12)
    elapsed = data["next", "elapsed_steps"].squeeze(-1)
    assert elapsed.max() == 5 and torch.isfinite(data["next", "reward"]).all()
    done = data["next", "done"].squeeze(-1)
    assert done[:, 4].all() and done[:, 9].all()  # every sub-env ran into its limit at steps 5 and 10
    assert (elapsed[:, 5] == 1).all()  # and started over
    env.close()
