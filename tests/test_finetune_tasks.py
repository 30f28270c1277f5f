"""``dmpo-finetune`` runs on every registered task (ManiSkill3 and gymnasium-robotics).

A small randomly initialised ``dmpo`` checkpoint with the task's state / action sizes goes through
two PPO iterations on the real simulator (two envs in a ``SerialEnv``, TorchRL ``Collector``); the
actor weights must move, every logged number must be finite, and the saved checkpoint must load
with ``DMPOPolicy.from_pretrained``.
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file

from lerobot_dmpo.envs.tasks import get_task, list_tasks
from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from torchrl_ext.finetune import FinetuneConfig, run
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


@pytest.mark.parametrize("task", list_tasks())
def test_finetune_runs_on_task(task, tmp_path):
    spec = get_task(task)
    policy, pre, post = tiny_dmpo_policy(spec.state_dim, spec.action_dim, horizon=4, n_action_steps=2, seed=0)
    ckpt = tmp_path / "bc" / "pretrained_model"
    for obj in (policy, pre, post):
        obj.save_pretrained(ckpt)
    out = tmp_path / "ppo"
    cfg = FinetuneConfig(
        checkpoint=str(ckpt), task=task, output_dir=str(out), seed=0, num_envs=2, max_episode_steps=16,
        env_steps_per_batch=32, total_env_steps=64, minibatch_size=8, num_epochs=2, actor_lr=1e-3,
        critic_warmup_iters=0, target_kl=None, bc_coeff=0.1, eval_every=0, eval_episodes=1, save_every=0,
        progress=False,
    )
    summary = run(cfg)
    assert summary["iteration"] == 2 and summary["env_steps"] == 64

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "approx_kl" in r]
    assert [r["iteration"] for r in train_rows] == [1, 2]
    for row in train_rows:
        for key in ("approx_kl", "clip_fraction", "explained_variance", "loss_critic", "loss_bc", "fps"):
            assert math.isfinite(row[key]), (key, row[key])
        assert row["actor_trained"]
    ev = summary["final_eval"]  # one held-out episode: solved or not, at least one decision
    assert ev["eval_success"] in (0.0, 1.0) and ev["eval_sampled_success"] in (0.0, 1.0) and ev["eval_decisions"] >= 1

    before = load_file(ckpt / "model.safetensors")
    ft_path = summary["checkpoint"]
    after = load_file(f"{ft_path}/model.safetensors")
    moved = [k for k in before if k.startswith("model.") and not torch.equal(before[k], after[k])]
    assert moved, "PPO left every actor weight unchanged"
    loaded = DMPOPolicy.from_pretrained(ft_path)
    assert loaded.config.action_feature.shape == (spec.action_dim,)
