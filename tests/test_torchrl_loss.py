"""DMPOLoss: ClipPPOLoss semantics on a DMPO actor, BC regulariser and schedule, bad inputs."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator

from torchrl_ext.actors import DMPOActor
from torchrl_ext.checkpoint import load_dmpo_checkpoint
from torchrl_ext.critics import make_dmpo_critic
from torchrl_ext.objectives.dmpo import BCSchedule, DMPOLoss
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def bundle():
    return tiny_dmpo_policy(state_dim=4, action_dim=2, horizon=4, n_action_steps=2)


def _batch(actor, *batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation.state": torch.randn(*batch, 4, generator=g)}, list(batch))
    torch.manual_seed(seed)
    td = actor(td)
    td["advantage"] = torch.randn(*batch, 1, generator=g)
    td["value_target"] = torch.randn(*batch, 1, generator=g)
    return td


def _loss(bundle, num_steps=1, **kwargs):
    actor = DMPOActor(bundle[0], num_steps=num_steps)
    critic = make_dmpo_critic(actor, hidden_sizes=(32,))
    return actor, critic, DMPOLoss(actor, critic, **kwargs)


@pytest.mark.parametrize("num_steps", [1, 2])
def test_unchanged_parameters_ratio_one(bundle, num_steps):
    actor, _, loss = _loss(bundle, num_steps, entropy_coeff=0.0)
    td = _batch(actor, 64)
    out = loss(td)
    assert out["clip_fraction"].item() == 0.0
    assert out["max_ratio"].item() == 1.0 and out["mean_ratio"].item() == 1.0
    assert out["kl_approx"].item() == 0.0
    torch.testing.assert_close(out["loss_objective"], -td["advantage"].mean(), rtol=0, atol=0)
    torch.testing.assert_close(out["ESS"], torch.ones(()), rtol=0, atol=1e-6)
    # BC regulariser is exactly zero at the reference weights
    assert out["loss_bc"].item() == 0.0 and out["bc_mse"].item() == 0.0
    for key in ("explained_variance", "entropy", "loss_critic", "loss_entropy"):
        assert key in out.keys()


def test_critic_and_actor_gradients_are_separate(bundle):
    actor, critic, loss = _loss(bundle)
    with torch.no_grad():  # move away from the reference so the BC term has a gradient
        for p in actor.model.velocity.parameters():
            p.add_(0.01 * torch.randn_like(p))
    td = _batch(actor, 32)
    out = loss(td)
    actor_params = list(actor.parameters())
    critic_params = list(critic.parameters())

    out["loss_critic"].backward(retain_graph=True)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in actor_params)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critic_params)
    for p in critic_params:
        p.grad = None

    (out["loss_objective"] + out["loss_entropy"] + out["loss_bc"]).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic_params)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor_params)
    assert out["loss_bc"].item() > 0
    # the frozen reference never gets gradients
    assert all(p.grad is None for p in loss.reference_network.parameters())


def test_set_keys_renamed_and_nested(bundle):
    policy = bundle[0]
    actor = DMPOActor(
        policy, observation_keys=[("obs", "state")], action_key=("agent", "act"),
        log_prob_key=("agent", "lp"), noise_key=("agent", "noise"),
    )
    critic = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]),
                           in_keys=[("obs", "state")], out_keys=[("critic", "V")])
    loss = DMPOLoss(actor, critic)
    assert loss.tensor_keys.action == ("agent", "act")
    assert loss.tensor_keys.sample_log_prob == ("agent", "lp")
    loss.set_keys(advantage=("agent", "adv"), value_target=("agent", "vt"), value=("critic", "V"))
    g = torch.Generator().manual_seed(0)
    td = TensorDict({"obs": {"state": torch.randn(16, 4, generator=g)}}, [16])
    td = actor(td)
    td["agent", "adv"] = torch.randn(16, 1, generator=g)
    td["agent", "vt"] = torch.randn(16, 1, generator=g)
    out = loss(td)
    torch.testing.assert_close(out["loss_objective"], -td["agent", "adv"].mean(), rtol=0, atol=0)
    assert torch.isfinite(out["loss_critic"])
    assert ("obs", "state") in loss.in_keys and ("agent", "act") in loss.in_keys
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(not_a_key="x")
    # missing renamed advantage -> the loss computes it with GAE from the critic
    out2 = loss(td.exclude(("agent", "adv"), ("agent", "vt")).set(("next", "obs", "state"), td["obs", "state"])
                .set(("next", "reward"), torch.zeros(16, 1)).set(("next", "done"), torch.zeros(16, 1, dtype=torch.bool))
                .set(("next", "terminated"), torch.zeros(16, 1, dtype=torch.bool)))
    assert torch.isfinite(out2["loss_objective"])


@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
def test_reductions(bundle, reduction):
    actor, _, loss = _loss(bundle, reduction=reduction)
    with torch.no_grad():
        for p in actor.model.velocity.parameters():
            p.add_(0.01 * torch.randn_like(p))
    td = _batch(actor, 3, 5)
    out = loss(td)
    for key in ("loss_objective", "loss_critic", "loss_entropy", "loss_bc"):
        expected = (3, 5) if reduction == "none" else ()
        assert out[key].shape == expected, (key, out[key].shape)
    if reduction != "none":
        loss.reduction = "none"
        ref = loss(td)
        red = torch.mean if reduction == "mean" else torch.sum
        torch.testing.assert_close(out["loss_objective"], red(ref["loss_objective"]))
        torch.testing.assert_close(out["loss_bc"], red(ref["loss_bc"]))


def test_mask_excludes_invalid_rows(bundle):
    actor, _, loss = _loss(bundle, reduction="mean")
    td = _batch(actor, 8)
    mask = torch.tensor([True] * 5 + [False] * 3)
    td["collector", "mask"] = mask
    td["advantage"][~mask] = float("nan")  # masked rows may hold anything
    out = loss(td)
    torch.testing.assert_close(out["loss_objective"], -td["advantage"][mask].mean())


def test_nan_advantage_raises(bundle):
    actor, _, loss = _loss(bundle)
    td = _batch(actor, 8)
    td["advantage"][2] = float("nan")
    with pytest.raises(ValueError, match="advantage .* NaN"):
        loss(td)


def test_bc_schedules_and_step():
    assert BCSchedule("constant", 0.3)(100) == 0.3
    lin = BCSchedule("linear", 1.0, 0.0, num_steps=4)
    assert [lin(n) for n in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    exp = BCSchedule("exponential", 1.0, 0.1, rate=0.5)
    assert exp(0) == 1.0 and exp(1) == pytest.approx(0.55) and exp(50) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="unknown"):
        BCSchedule("cosine")


def test_loss_schedule_state_and_bc_value(bundle):
    actor, _, loss = _loss(bundle, bc_schedule=BCSchedule("linear", 0.2, 0.0, num_steps=2))
    assert loss.bc_coeff.item() == pytest.approx(0.2)
    assert loss.step_schedule() == pytest.approx(0.1)
    state = copy.deepcopy(loss.state_dict())
    assert int(state["bc_schedule_step"]) == 1
    loss.step_schedule()
    assert loss.bc_coeff.item() == 0.0
    loss.load_state_dict(state)
    assert loss.bc_coeff.item() == pytest.approx(0.1) and int(loss.bc_schedule_step) == 1
    loss.bc_coeff = 0.5  # schedulable buffer: in-place assignment
    assert loss.bc_coeff.item() == 0.5
    # BC value: lambda * ||a_theta(e=0) - a_ref(e=0)||^2, summed over the chunk
    with torch.no_grad():
        for p in actor.model.velocity.parameters():
            p.add_(0.01 * torch.randn_like(p))
    td = _batch(actor, 6)
    out = loss(td)
    a_t, _ = actor.deterministic_chunk(td)
    a_r, _ = actor.deterministic_chunk(td, model=loss.reference_network)
    expected = 0.5 * (a_t - a_r).pow(2).sum((-2, -1)).mean()
    torch.testing.assert_close(out["loss_bc"], expected)


def test_dispersive_term(bundle):
    actor, _, loss = _loss(bundle, dispersive_coeff=0.5, dispersive_layer="obs_embedding")
    td = _batch(actor, 16)
    out = loss(td)
    assert "loss_dispersive" in out.keys() and out["loss_dispersive"].shape == ()
    out["loss_dispersive"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.model.encoder.parameters())
    _, _, loss2 = _loss(bundle, dispersive_coeff=0.5, dispersive_layer="mid")
    assert torch.isfinite(loss2(td)["loss_dispersive"])


@pytest.mark.parametrize("layer", ["obs_embedding", "mid"])
def test_dispersive_coefficient_scheduled_up_from_zero_switches_the_term_on(bundle, layer):
    actor, _, loss = _loss(bundle, dispersive_coeff=0.0, dispersive_layer=layer)
    td = _batch(actor, 16)
    assert loss(td)["loss_dispersive"].item() == 0.0
    loss.dispersive_coeff.fill_(0.5)  # what a schedule of the buffer does
    out = loss(td)
    assert out["loss_dispersive"].abs().item() > 0
    out["loss_dispersive"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.model.parameters())


@pytest.mark.parametrize("num_steps", [1, 2])
def test_in_keys_name_everything_get_dist_reads(bundle, num_steps):
    actor, _, loss = _loss(bundle, num_steps)
    assert actor.noise_key in loss.in_keys
    assert (actor.chain_key in loss.in_keys) == (num_steps > 1)
    td = _batch(actor, 8)
    loss(td.select(*loss.in_keys, "advantage", "value_target", strict=False))  # enough to compute the loss


def test_non_dmpo_actor_and_checkpoint_raise(bundle, tmp_path):
    critic = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[8]), in_keys=["observation.state"])
    with pytest.raises(TypeError, match="DMPOActor"):
        DMPOLoss(critic, critic)
    ckpt = tmp_path / "pretrained_model"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "diffusion"}))
    with pytest.raises(ValueError, match="'diffusion' policy checkpoint, not a 'dmpo'"):
        load_dmpo_checkpoint(ckpt)
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_dmpo_checkpoint(tmp_path)


def test_env_mismatch_errors():
    from torchrl_ext.envs import make_dmpo_env

    pol, pre, post = tiny_dmpo_policy(state_dim=5, action_dim=2)
    with pytest.raises(ValueError, match=r"observation 'observation.state' has shape \(4,\).*\(5,\)"):
        make_dmpo_env("toy_reach", DMPOActor(pol, preprocessor=pre, postprocessor=post))
    pol, pre, post = tiny_dmpo_policy(state_dim=4, action_dim=3)
    with pytest.raises(ValueError, match="action dimension mismatch"):
        make_dmpo_env("toy_reach", DMPOActor(pol, preprocessor=pre, postprocessor=post))
    pol, pre, post = tiny_dmpo_policy(state_dim=4, action_dim=2)
    actor = DMPOActor(pol, preprocessor=pre, postprocessor=post, observation_keys=["observation.environment_state"])
    with pytest.raises(KeyError, match="observation.environment_state"):
        make_dmpo_env("toy_reach", actor)
    with pytest.raises(ValueError, match="processors"):
        make_dmpo_env("toy_reach", DMPOActor(pol))
