"""``dmpo-finetune`` with TorchRL's multi-process collectors (``--collector=multi_sync|multi_async``).

Two worker processes on CPU, each with its own ``toy_reach`` envs, receive the weights through
``SharedMemWeightSyncScheme(atomic=True)``. Checked: the workers act with the weights pushed after an
update (and only then), every batch holds exactly ``frames_per_batch`` decisions, the executed env steps
are exactly the steps the workers' envs ran, and a ``multi_sync`` run writes checkpoints / metrics and
resumes like the uninterrupted run. The workers are forked (``collector_start_method=fork``: a second
instead of re-importing torch, TorchRL and LeRobot per worker); one slow test runs the default ``spawn``.
"""

from __future__ import annotations

import functools
import json
import os
import pickle
import uuid
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from torchrl_ext.envs import LeRobotGymEnv, ToyReachEnv, executed_env_steps
from torchrl_ext.finetune import ActorSpec, FinetuneConfig, main, make_multi_collector, run, worker_factories
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("bc") / "pretrained_model"
    policy, pre, post = tiny_dmpo_policy(4, 2, horizon=4, n_action_steps=2, seed=0)
    for obj in (policy, pre, post):
        obj.save_pretrained(path)
    return path


class _CountingToyReach(ToyReachEnv):
    """``toy_reach`` that records, in a file of its own, how many env steps it has run (in whatever process)."""

    def __init__(self, count_dir: str):
        super().__init__()
        self._count_file = Path(count_dir) / f"{os.getpid()}-{uuid.uuid4().hex}.steps"
        self._steps = 0

    def step(self, action):
        out = super().step(action)
        self._steps += 1
        self._count_file.write_text(str(self._steps))
        return out


def _counting_env(count_dir: str) -> LeRobotGymEnv:
    return LeRobotGymEnv(_CountingToyReach(count_dir))


def _counted_steps(count_dir: Path) -> int:
    return sum(int(f.read_text()) for f in count_dir.glob("*.steps"))


def test_workers_act_with_the_pushed_weights_and_batches_are_exact(ckpt, tmp_path):
    counts = tmp_path / "counts"
    counts.mkdir()
    spec = ActorSpec(algo="dmpo", checkpoint=str(ckpt), exploration_sigma_min=0.1, exploration_sigma_max=1.0)
    actor, reference = spec.build(), spec.build()  # reference: keeps the initial weights
    env_fn, policy_fn = worker_factories(spec, functools.partial(_counting_env, str(counts)), num_envs=2)
    # what spawn sends to the workers: plain pickles of module-level functions, no weights
    for fn in (env_fn, policy_fn):
        assert len(pickle.dumps(fn)) < 4096
    collector = make_multi_collector("multi_sync", actor, env_fn, policy_fn, num_workers=2, frames_per_batch=32,
                                     envs_per_worker=2, start_method="fork")
    try:
        collector.set_seed(0)
        batches = iter(collector)

        def consistent(net, data) -> bool:  # the stored log-probs are those of `net`'s weights
            with torch.no_grad():
                lp = net.get_dist(data).log_prob(data["action"])
            return torch.allclose(lp, data["action_log_prob"], rtol=0, atol=1e-3)

        d0 = next(batches)
        assert d0.batch_size == (4, 8) and d0.numel() == 32  # [2 workers x 2 envs, 8 decisions]: exact
        assert consistent(actor, d0)
        assert (d0["next", "policy_version"] == 0).all()

        # change the weights in the main process: u(e, obs) = 50 everywhere, so a = e - 50 + noise
        out_proj = actor.model.velocity.out_proj
        with torch.no_grad():
            out_proj.weight.zero_()
            out_proj.bias.fill_(50.0)
        d1 = next(batches)  # not pushed yet: the workers act with their private copy of the old version
        assert consistent(reference, d1) and not consistent(actor, d1)
        assert d1["action"].abs().max() < 10

        collector.update_policy_weights_()
        d2 = next(batches)
        assert consistent(actor, d2) and not consistent(reference, d2)
        assert (d2["action"] < -40).all()  # every action of both workers: e - 50 + sigma * z
        assert (d2["next", "policy_version"] == 1).all()

        frames = [d.numel() for d in (d0, d1, d2)]
        steps = [executed_env_steps(d) for d in (d0, d1, d2)]
        assert frames == [32, 32, 32]
        assert all(32 <= s <= 64 for s in steps)  # n_action_steps = 2; a chunk cut by an episode's end runs 1
        assert sum(steps) == _counted_steps(counts)  # exactly the steps the workers' envs ran
    finally:
        collector.shutdown()


def _cfg(ckpt: Path, out: Path, **kw) -> FinetuneConfig:
    base = dict(
        checkpoint=str(ckpt), task="toy_reach", output_dir=str(out), seed=0, num_envs=4, collector="multi_sync",
        collector_workers=2, collector_start_method="fork", env_steps_per_batch=64, minibatch_size=16,
        num_epochs=2, actor_lr=3e-5, exploration_sigma_min=0.1, exploration_sigma_max=1.0, reward_scale=0.1,
        bc_coeff=0.2, critic_warmup_iters=1, eval_every=0, eval_episodes=2, save_every=2, progress=False,
    )
    base.update(kw)
    return FinetuneConfig(**base)


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_multi_sync_run_checkpoints_counts_env_steps_and_resumes_like_the_uninterrupted_run(ckpt, tmp_path):
    """3 iterations at once vs. 2 + a resume to 3: the same metrics (env steps included) and weights."""
    run(_cfg(ckpt, tmp_path / "once", total_env_steps=192))
    assert main([f"--checkpoint={ckpt}", "--task=toy_reach", f"--output_dir={tmp_path / 'twice'}", "--seed=0",
                 "--num_envs=4", "--collector=multi_sync", "--collector_workers=2", "--collector_start_method=fork",
                 "--env_steps_per_batch=64", "--minibatch_size=16", "--num_epochs=2", "--actor_lr=3e-5",
                 "--exploration_sigma_min=0.1", "--exploration_sigma_max=1.0", "--reward_scale=0.1", "--bc_coeff=0.2",
                 "--critic_warmup_iters=1", "--eval_every=0", "--eval_episodes=2", "--save_every=2", "--progress=false",
                 "--total_env_steps=128"]) == 0
    assert main(["--resume=true", f"--output_dir={tmp_path / 'twice'}", "--total_env_steps=192"]) == 0

    once, twice = _rows(tmp_path / "once"), _rows(tmp_path / "twice")
    train = [r for r in once if "approx_kl" in r]
    assert [r["iteration"] for r in train] == [1, 2, 3]
    steps = [0] + [r["env_steps"] for r in train]
    # 32 decisions per batch (4 envs x 8), each 2 env steps unless an episode ended after the first
    assert all(32 <= b - a <= 64 for a, b in zip(steps, steps[1:], strict=False)), steps
    assert all(r["policy_lag"] == 0 for r in train)  # multi_sync: every batch from the last pushed weights
    summary = json.loads((tmp_path / "once" / "summary.json").read_text())
    assert summary["env_steps"] == steps[-1] >= 192 and summary["iteration"] == 3
    state = torch.load(tmp_path / "once" / "checkpoints" / "000002" / "training_state.pt", weights_only=True)
    assert state["env_steps"] == steps[2] and state["config"]["collector"] == "multi_sync"
    assert sorted(p.name for p in (tmp_path / "once" / "checkpoints").iterdir()) == ["000002", "000003", "last"]

    assert [r["iteration"] for r in twice] == [r["iteration"] for r in once] == [0, 1, 2, 3, 3]
    for a, b in zip(once, twice, strict=True):
        timing = ("wall_s", "fps", "collect_s", "update_s")
        assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    wa, wb = (load_file(tmp_path / n / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
              for n in ("once", "twice"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_multi_async_run(ckpt, tmp_path):
    """Each batch is one worker's: 2 envs x 16 decisions; the workers keep collecting during the update."""
    out = tmp_path / "async"
    summary = run(_cfg(ckpt, out, collector="multi_async", total_env_steps=192, save_every=0))
    train = [r for r in _rows(out) if "approx_kl" in r]
    steps = [0] + [r["env_steps"] for r in train]
    assert len(train) >= 3 and summary["env_steps"] == steps[-1] >= 192
    assert all(32 <= b - a <= 64 for a, b in zip(steps, steps[1:], strict=False)), steps
    assert all(r["policy_lag"] >= 0 for r in train)
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_config_validation():
    with pytest.raises(ValueError, match=r"--collector='multi'.*\('single', 'multi_sync', 'multi_async'\)"):
        FinetuneConfig(collector="multi")
    with pytest.raises(ValueError, match="--num_envs=5 .* multiple of --collector_workers=2"):
        FinetuneConfig(collector="multi_sync", num_envs=5, collector_workers=2)
    with pytest.raises(ValueError, match="--collector_workers must be >= 1"):
        FinetuneConfig(collector="multi_sync", collector_workers=0)
    with pytest.raises(ValueError, match="--collector_start_method='thread'"):
        FinetuneConfig(collector_start_method="thread")
    assert FinetuneConfig(num_envs=6, collector="multi_async", collector_workers=3).envs_per_worker == 2
    assert FinetuneConfig(num_envs=6).envs_per_worker == 6


@pytest.mark.slow
def test_multi_sync_run_with_spawned_workers(ckpt, tmp_path):
    """The default start method: fresh worker processes rebuild actor and envs from the pickled factories."""
    out = tmp_path / "spawn"
    summary = run(_cfg(ckpt, out, collector_start_method="spawn", total_env_steps=128, save_every=0))
    train = [r for r in _rows(out) if "approx_kl" in r]
    assert [r["iteration"] for r in train] == [1, 2] and summary["env_steps"] == train[-1]["env_steps"] >= 128
    assert all(r["policy_lag"] == 0 for r in train)
