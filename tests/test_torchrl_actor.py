"""DMPOActor: shapes, exploration modes, hand-computed log-probs, entropy, env + collector wiring."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from lerobot_dmpo.generative.meanflow import time_grid
from torchrl_ext.actors import ChainDistribution, DMPOActor
from torchrl_ext.critics import make_dmpo_critic
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def bundle():
    return tiny_dmpo_policy(state_dim=4, action_dim=2, horizon=4, n_action_steps=2)


def _obs(*batch, d=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation.state": torch.randn(*batch, d, generator=g)}, list(batch))


@pytest.mark.parametrize("num_steps", [1, 3])
@pytest.mark.parametrize("batch", [(), (5,), (3, 4)])
def test_output_shapes(bundle, num_steps, batch):
    actor = DMPOActor(bundle[0], num_steps=num_steps)
    out = actor(_obs(*batch))
    assert out["action"].shape == (*batch, 2, 2)
    assert out["dmpo_noise"].shape == (*batch, 4, 2)
    assert out["action_log_prob"].shape == batch
    if num_steps > 1:
        assert out["dmpo_chain"].shape == (*batch, num_steps - 1, 4, 2)
    else:
        assert "dmpo_chain" not in out.keys()
    assert not out["action"].requires_grad and not out["action_log_prob"].requires_grad
    dist = actor.get_dist(out)
    assert dist.batch_shape == batch and dist.event_shape == (2, 2)
    torch.testing.assert_close(dist.log_prob(out["action"]), out["action_log_prob"], rtol=0, atol=0)


def test_log_prob_matches_hand_computed_gaussian(bundle):
    policy = bundle[0]
    actor = DMPOActor(policy)
    td = actor(_obs(6))
    m = actor.model
    obs = policy.prepare_observation({"observation.state": td["observation.state"]})
    with torch.no_grad():
        cond = m.encode(obs)
        e = td["dmpo_noise"]
        one, zero = torch.ones(6), torch.zeros(6)
        mu = e - m.u(e, one, zero, cond)
        sigma = m.exploration_std(e, cond, one)
    cfg = policy.config
    rows = slice(cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps)
    mu, sigma, a = mu[:, rows], sigma[:, rows], td["action"]
    hand = (-0.5 * ((a - mu) / sigma) ** 2 - sigma.log() - 0.5 * math.log(2 * math.pi)).sum((-2, -1))
    torch.testing.assert_close(td["action_log_prob"], hand, rtol=1e-5, atol=1e-5)
    assert (sigma >= cfg.exploration_sigma_min).all() and (sigma <= cfg.exploration_sigma_max).all()
    torch.testing.assert_close(actor.get_dist(td).log_prob(a), hand, rtol=1e-5, atol=1e-5)


def test_chain_log_prob_is_sum_over_jumps(bundle):
    policy = bundle[0]
    actor = DMPOActor(policy, num_steps=2)
    td = actor(_obs(5))
    m = actor.model
    obs = policy.prepare_observation({"observation.state": td["observation.state"]})
    grid = time_grid(2)
    with torch.no_grad():
        cond = m.encode(obs)
        z0, z1 = td["dmpo_noise"], td["dmpo_chain"][:, 0]
        total = torch.zeros(5)
        for k, (z, nxt) in enumerate([(z0, z1), (z1, td["action"])]):
            t, r = grid[k].expand(5), grid[k + 1].expand(5)
            mu = z - (grid[k] - grid[k + 1]) * m.u(z, t, r, cond)
            sigma = m.exploration_std(z, cond, t)
            if k == 1:
                mu, sigma = mu[:, 0:2], sigma[:, 0:2]
            total += torch.distributions.Normal(mu, sigma).log_prob(nxt).sum((-2, -1))
    torch.testing.assert_close(td["action_log_prob"], total, rtol=1e-5, atol=1e-5)
    assert isinstance(actor.get_dist(td), ChainDistribution)


def test_entropy_matches_monte_carlo_one_step(bundle):
    actor = DMPOActor(bundle[0])
    td = actor(_obs(3))
    dist = actor.get_dist(td)
    torch.manual_seed(1)
    samples = dist.sample((20000,))
    mc = -dist.log_prob(samples).mean(0)
    torch.testing.assert_close(dist.entropy(), mc, rtol=0, atol=0.05)


def test_entropy_matches_monte_carlo_chain(bundle):
    # Chain entropy H(z_1, a | e): sum of per-jump entropies vs -log p over fresh chains.
    actor = DMPOActor(bundle[0], num_steps=2)
    obs = _obs(1).expand(20000).clone()
    torch.manual_seed(2)
    td = actor(obs)
    dist = actor.get_dist(td)
    with torch.no_grad():
        est = dist.entropy().mean()
        mc = -td["action_log_prob"].mean()
    assert abs(float(est - mc)) < 0.05, (float(est), float(mc))


def test_deterministic_mode_is_noise_free_one_step(bundle):
    policy = bundle[0]
    actor = DMPOActor(policy)
    td = _obs(4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = actor(td.clone())
        a2 = actor(td.clone())
    assert torch.equal(a1["action"], a2["action"])
    assert torch.equal(a1["dmpo_noise"], torch.zeros(4, 4, 2))
    policy.reset()
    chunk = policy.predict_action_chunk({"observation.state": td["observation.state"]}, noise=torch.zeros(4, 4, 2))
    policy.sync_ema_from_model()  # the actor copied EMA -> model at init: both are the same weights
    torch.testing.assert_close(a1["action"], chunk[:, 0:2], rtol=0, atol=1e-6)
    assert a1["action"].abs().max() <= policy.config.clip_sample_range
    # random mode explores
    r = actor(td.clone())
    assert not torch.equal(r["action"], a1["action"])


def test_get_dist_has_gradients_and_missing_noise_errors(bundle):
    actor = DMPOActor(bundle[0])
    td = actor(_obs(3))
    lp = actor.get_dist(td).log_prob(td["action"]).sum()
    lp.backward()
    grads = [p.grad for p in actor.model.velocity.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.model.exploration_std.parameters())
    actor.model.zero_grad()
    with pytest.raises(KeyError, match="dmpo_noise"):
        actor.get_dist(td.exclude("dmpo_noise"))
    with pytest.raises(KeyError, match="observation.state"):
        actor(TensorDict({"obs": torch.zeros(2, 4)}, [2]))


def test_actor_stays_in_eval_mode(bundle):
    actor = DMPOActor(bundle[0])
    actor.train()
    assert not actor.model.training


def test_critic_reads_observation(bundle):
    actor = DMPOActor(bundle[0])
    critic = make_dmpo_critic(actor, hidden_sizes=(32,))
    td = critic(_obs(3, 5))
    assert td["state_value"].shape == (3, 5, 1)
    assert not set(map(id, critic.parameters())) & set(map(id, actor.parameters()))


def test_env_rollout_and_collector(bundle):
    from torchrl.collectors import Collector

    from torchrl_ext.envs import make_dmpo_env

    policy, pre, post = bundle
    actor = DMPOActor(policy, preprocessor=pre, postprocessor=post)
    env = make_dmpo_env("toy_reach", actor, num_envs=2)
    env.set_seed(0)
    ro = env.rollout(16, actor, break_when_any_done=False)
    assert ro.batch_size == (2, 16)
    assert ro["action"].shape == (2, 16, 2, 2)
    # 30-step episodes, 2 env steps per macro step: done after 15 macro steps
    assert ro["next", "done"][:, 14].all() and not ro["next", "done"][:, :14].any()
    assert ro["next", "step_count"][0, 14].item() == 15
    collector = Collector(env, actor, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action_log_prob"].shape == (2, 4)
