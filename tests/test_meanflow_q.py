"""MeanFlow Q-learning (``torchrl_ext.objectives.MeanFlowQLoss``): best-of-K targets by hand, alpha's
direction, gradient isolation, target updates, ``set_keys``, and offline learning toward a known best action."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_ext.actors import DMPOActor
from torchrl_ext.objectives import BestOfKActor, MeanFlowQLoss, make_dmpo_qvalue
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)
H, N_EXEC, A, S = 4, 2, 2, 4


def _actor(seed=0):
    policy, _, _ = tiny_dmpo_policy(S, A, horizon=H, n_action_steps=N_EXEC, seed=seed)
    return DMPOActor(policy)


class _KnownQ(nn.Module):
    """``Q(s, a) = -sum (a - w)^2`` over the executed rows: its best action is ``w`` everywhere."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor(0.3))

    def forward(self, obs, action):
        return -(action - self.w).square().sum((-2, -1)).unsqueeze(-1)


def _known_q_loss(**kw):
    actor = _actor()
    q = TensorDictModule(_KnownQ(), in_keys=["observation.state", "action"], out_keys=["state_action_value"])
    return actor, MeanFlowQLoss(actor, q, **kw)


def _batch(b=8, seed=0, terminated=False):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation.state": torch.rand(b, S, generator=g) * 2 - 1,
        "action": torch.rand(b, N_EXEC, A, generator=g) * 2 - 1,
        "action_chunk": torch.rand(b, H, A, generator=g) * 2 - 1,
        "next": {"observation.state": torch.rand(b, S, generator=g) * 2 - 1,
                 "reward": torch.rand(b, 1, generator=g),
                 "done": torch.full((b, 1), terminated), "terminated": torch.full((b, 1), terminated)},
    }, [b])


def _by_hand_candidates(actor, obs, noise):
    """Executed rows of the one-step chunks of ``noise`` ``(K, B, H, A)`` at ``obs`` ``(B, S)``."""
    k, b = noise.shape[:2]
    with torch.no_grad():
        chunk = actor.model.generate_actions({"observation.state": obs.repeat(k, 1).unsqueeze(1)},
                                             noise=noise.reshape(k * b, H, A), num_steps=1)
    return chunk.clamp(-1, 1)[:, actor.window].reshape(k, b, N_EXEC, A)


def test_critic_target_is_the_best_of_k_candidates():
    actor, loss = _known_q_loss(num_candidates=5, gamma=0.9)
    td = _batch()
    k, b = 5, td.batch_size[0]
    torch.manual_seed(7)
    _, crit = loss.qvalue_loss(td)
    torch.manual_seed(7)  # the same candidate noise, drawn as qvalue_loss draws it
    noise = torch.randn(k * b, H, A).reshape(k, b, H, A)
    rows = _by_hand_candidates(actor, td["next", "observation.state"], noise)
    q = -(rows - 0.3).square().sum((-2, -1))  # (K, B), every critic is w = 0.3 (min = max: resampling keeps it)
    target = td["next", "reward"].squeeze(-1) + 0.9 * q.max(0).values
    torch.testing.assert_close(crit["target_value"], target.mean())
    assert (q.max(0).values > q.mean(0)).all()  # the max, not the average, of the candidates
    # terminated transitions do not bootstrap
    td_end = _batch(terminated=True)
    _, crit_end = loss.qvalue_loss(td_end)
    torch.testing.assert_close(crit_end["target_value"], td_end["next", "reward"].mean())
    # best_of_k returns the argmax candidate itself
    g = torch.Generator().manual_seed(3)
    chosen, value, all_q = loss.best_of_k(td.get("next"), generator=g)
    noise = torch.randn(k * b, H, A, generator=torch.Generator().manual_seed(3)).reshape(k, b, H, A)
    rows = _by_hand_candidates(actor, td["next", "observation.state"], noise)
    best = all_q.argmax(0)
    torch.testing.assert_close(chosen, rows[best, torch.arange(b)])
    torch.testing.assert_close(value, -(chosen - 0.3).square().sum((-2, -1)))


@pytest.mark.parametrize("target, direction", [(1e-6, +1), (1e6, -1)])
def test_alpha_rises_when_the_policy_strays_from_the_data_and_falls_otherwise(target, direction):
    _, loss = _known_q_loss(mfi_target=target, alpha_init=1.0)
    opt = torch.optim.SGD([loss.log_alpha], lr=1e-7 if target > 1 else 0.1)
    before = float(loss.alpha)
    out = loss(_batch())
    opt.zero_grad()
    out["loss_alpha"].backward()
    opt.step()
    after = float(loss.alpha)
    assert (after - before) * direction > 0, (before, after, float(out["mfi_loss"]))
    # a fixed alpha never moves and its loss carries no gradient
    _, fixed = _known_q_loss(fixed_alpha=True, alpha_init=2.0)
    out = fixed(_batch())
    assert float(out["loss_alpha"]) == 0.0 and float(fixed.alpha) == pytest.approx(2.0)


def test_first_batch_sets_the_mfi_target_from_the_bc_level():
    _, loss = _known_q_loss(mfi_target_ratio=1.5)
    assert torch.isnan(loss.mfi_target)
    out = loss(_batch())
    assert float(loss.mfi_target) == pytest.approx(1.5 * float(out["mfi_loss"]))
    loss(_batch(seed=1))
    assert float(loss.mfi_target) == pytest.approx(1.5 * float(out["mfi_loss"]))  # set once


def test_actor_loss_reaches_only_the_actor_and_critic_loss_only_the_critics():
    actor = _actor()
    loss = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(32,)))
    out = loss(_batch())
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_params = list(loss.qvalue_network_params.values(True, True))
    out["loss_actor"].backward(retain_graph=True)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor_params)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic_params)
    loss.zero_grad(set_to_none=True)
    out["loss_qvalue"].backward()
    assert all(p.grad is not None for p in critic_params) and any(p.grad.abs().sum() > 0 for p in critic_params)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in actor_params)
    assert all(p.grad is None for p in loss.target_qvalue_network_params.values(True, True))
    # the ensemble's critics were re-initialised independently (not copies of one another)
    w = next(iter(loss.qvalue_network_params.values(True, True)))
    assert w.shape[0] == 2 and not torch.equal(w[0], w[1])


def test_target_critics_follow_the_soft_update_rule():
    from torchrl.objectives import SoftUpdate

    actor = _actor()
    loss = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(32,)))
    updater = SoftUpdate(loss, tau=0.1)
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    params = {k: v.detach().clone() for k, v in loss.qvalue_network_params.items(True, True)}
    targets = {k: v.detach().clone() for k, v in loss.target_qvalue_network_params.items(True, True)}
    updater.step()
    for k, new in loss.target_qvalue_network_params.items(True, True):
        torch.testing.assert_close(new, 0.9 * targets[k] + 0.1 * params[k])


def test_set_keys_renames_every_key():
    actor = _actor()
    loss = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(32,), action_key="act", value_key="qv"))
    names = dict(action="act", chunk="chk", value="qv", reward="rew", done="dn", terminated="term",
                 priority="prio", priority_weight="pw")
    loss.set_keys(**names)
    assert set(vars(loss.tensor_keys)) == set(names)  # every accepted key was renamed
    td = _batch()
    td.rename_key_("action", "act")
    td.rename_key_("action_chunk", "chk")
    for a, b in (("reward", "rew"), ("done", "dn"), ("terminated", "term")):
        td.rename_key_(("next", a), ("next", b))
    assert set(loss.in_keys) <= set(td.keys(True, True))
    out = loss(td)
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_qvalue"]) and "prio" in td.keys()
    acting = BestOfKActor(loss)
    assert acting.out_keys == ["act", "chk"]
    acted = acting(td.select("observation.state"))
    assert acted["act"].shape == (8, N_EXEC, A) and acted["chk"].shape == (8, acting.loss.actor_network.horizon, A)
    window = acting.loss.actor_network.window
    assert torch.equal(acted["chk"][:, window], acted["act"])  # the executed rows are the chunk's


def test_offline_training_moves_the_policy_toward_the_known_best_action():
    """Mixed-quality data at one state: 30% good chunks near a* = 0.5 (every coordinate), 70% uniform in
    [-1, 1]; the reward is -||a - a*||^2 on the executed rows. BC would reproduce the mixture; MeanFlow
    Q-learning (MeanFlow identity loss on the same data + the critic) moves the one-step policy to a*."""
    actor = _actor()
    loss = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(64, 64)), num_candidates=2,
                         alpha_init=0.3, fixed_alpha=True, gamma=0.0)
    opt_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4)
    opt_critic = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    probe = TensorDict({"observation.state": torch.zeros(256, S)}, [256])

    def distance() -> float:
        with torch.no_grad():
            noise = torch.randn(256, H, A, generator=torch.Generator().manual_seed(1))
            rows = loss._chunks(probe, noise)[:, actor.window]
        return float((rows - 0.5).abs().mean())

    before = distance()
    for step in range(200):
        b = 64
        good = torch.rand(b, 1, 1, generator=g) < 0.3
        chunk = torch.where(good, 0.5 + 0.1 * torch.randn(b, H, A, generator=g),
                            torch.rand(b, H, A, generator=g) * 2 - 1).clamp(-1, 1)
        td = TensorDict({
            "observation.state": torch.zeros(b, S), "action_chunk": chunk, "action": chunk[:, actor.window],
            "next": {"observation.state": torch.zeros(b, S),
                     "reward": -(chunk[:, actor.window] - 0.5).square().sum((-2, -1)).unsqueeze(-1),
                     "done": torch.ones(b, 1, dtype=torch.bool), "terminated": torch.ones(b, 1, dtype=torch.bool)},
        }, [b])
        out = loss(td)
        opt_critic.zero_grad()
        opt_actor.zero_grad()
        train_actor = step >= 100  # critic warm-up
        (out["loss_qvalue"] + (out["loss_actor"] if train_actor else 0.0)).backward()  # isolated gradients
        opt_critic.step()
        if train_actor:
            opt_actor.step()
    after = distance()
    print(f"mean |a - a*| of the one-step policy: {before:.3f} -> {after:.3f}")
    # the data's own mean |a - a*| is ~0.47 (0.3 x 0.08 + 0.7 x 0.625): the policy ends well inside the good mode
    assert after < 0.3 and after < 0.5 * before, (before, after)


def test_bc_weight_pulls_the_one_step_map_back_to_the_frozen_starting_policy():
    # beta dominates the actor loss (alpha fixed tiny; the known critic's term is O(1)): its step lowers bc_mse
    actor, loss = _known_q_loss(bc_weight=1e4, fixed_alpha=True, alpha_init=1e-8)
    td = _batch()
    out = loss(td)
    assert float(out["bc_mse"]) == 0.0  # the actor starts as the reference
    with torch.no_grad():
        for p in actor.model.velocity.parameters():
            p.add_(0.05 * torch.randn_like(p))
    torch.manual_seed(3)
    moved = loss(td)
    assert float(moved["bc_mse"]) > 1e-4
    loss.zero_grad()
    moved["loss_actor"].backward()
    params = [p for p in actor.model.velocity.parameters() if p.grad is not None]
    norm = torch.sqrt(sum(p.grad.square().sum() for p in params))
    with torch.no_grad():
        for p in params:
            p.sub_(5e-2 * p.grad / norm)  # a short normalised step along -grad
    torch.manual_seed(3)
    after = float(loss(td)["bc_mse"])
    print(f"bc_mse {float(moved['bc_mse']):.5f} -> {after:.5f}")
    assert after < 0.9 * float(moved["bc_mse"])
    assert all(not p.requires_grad for p in loss.reference_network.parameters())
    with pytest.raises(ValueError, match="bc_weight"):
        _known_q_loss(bc_weight=-1.0)
