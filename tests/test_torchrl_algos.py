"""DPPO and FPO beside DMPO: chain log-probabilities by hand, ratios of unchanged parameters, gradients
only where they belong, key renaming, algorithm/checkpoint mismatches, and a return that rises on the
toy task for every algorithm through ``dmpo-finetune``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D

from torchrl_ext.actors import DMPOActor, DPPOActor, FPOActor
from torchrl_ext.critics import make_dmpo_critic
from torchrl_ext.finetune import FinetuneConfig, run
from torchrl_ext.objectives import DMPOLoss, DPPOLoss, FPOLoss
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


def _obs(n: int = 6, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation.state": torch.rand(n, 4, generator=g) * 2 - 1}, [n])


def _diffusion_actor(**kw) -> DPPOActor:
    policy, pre, post = tiny_dmpo_policy(4, 2, generator="diffusion", num_inference_steps=4,
                                         diffusion_train_steps=20, diffusion_sampler="ddpm", seed=0)
    with torch.no_grad():  # a non-trivial network: the zero-initialised FiLM would hide the observation
        for p in policy.model.velocity.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.ema_model.load_state_dict(policy.model.state_dict())
    return DPPOActor(policy, preprocessor=pre, postprocessor=post, **kw)


def _with_advantage(td: TensorDict, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td["advantage"] = torch.randn(td.shape[0], 1, generator=g)
    td["value_target"] = torch.randn(td.shape[0], 1, generator=g)
    return td


def test_dppo_log_prob_is_the_sum_of_hand_computed_fine_tuned_transitions():
    torch.manual_seed(0)
    actor = _diffusion_actor(ft_steps=2, min_std=0.1)
    assert actor.first_ft == 2 and actor.frozen_model is not None
    td = actor(_obs())
    e, chain, a = td["dmpo_noise"], td["dmpo_chain"], td["action"]
    states = [e, *chain.unbind(1)]
    obs = {"observation.state": td["observation.state"].unsqueeze(1)}
    steps = actor.chain()
    expected = torch.zeros(6)
    with torch.no_grad():
        for k in range(4):
            net = actor.frozen_model if k < 2 else actor.model
            mean, gen_std = steps.step(net.u_fn(net.encode(obs)), states[k], k)
            std = max(gen_std, 0.1)  # DPPO's minimum std (DDPM's posterior std is below it late in the chain)
            if k == 3:
                target, mean = a, mean[:, actor.window]
            else:
                target = states[k + 1]
            if k >= 2:  # only the fine-tuned transitions count
                expected += D.Normal(mean, std).log_prob(target).flatten(1).sum(1)
    torch.testing.assert_close(td["action_log_prob"], expected, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(actor.get_dist(td).log_prob(a), td["action_log_prob"], rtol=0, atol=1e-5)


def test_dppo_ratio_is_one_before_an_update_and_gradients_reach_only_the_fine_tuned_network():
    torch.manual_seed(0)
    actor = _diffusion_actor(ft_steps=2)
    critic = make_dmpo_critic(actor, hidden_sizes=(16,))
    loss = DPPOLoss(actor, critic, entropy_coeff=0.01)
    td = _with_advantage(actor(_obs(16)))
    out = loss(td)
    assert float(out["clip_fraction"]) == 0.0
    assert float(out["kl_approx"]) == 0.0 and float(out["approx_kl"]) == 0.0
    torch.testing.assert_close(out["loss_objective"], -td["advantage"].mean(), rtol=0, atol=1e-6)
    (out["loss_objective"] + out["loss_entropy"]).backward()
    assert all(p.grad is None for p in actor.frozen_model.parameters())
    grads = [p.grad for p in actor.model.velocity.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    # the frozen first steps do not enter the density: changing their network leaves it unchanged
    lp = actor.get_dist(td).log_prob(td["action"]).detach()
    with torch.no_grad():
        for p in actor.frozen_model.parameters():
            p.add_(1.0)
    torch.testing.assert_close(actor.get_dist(td).log_prob(td["action"]).detach(), lp, rtol=0, atol=0)


def test_dppo_checkpoint_keeps_the_frozen_head_for_lerobot(tmp_path):
    from lerobot_dmpo.modeling_dmpo import DMPOPolicy
    from torchrl_ext.checkpoint import save_lerobot_checkpoint

    torch.manual_seed(0)
    actor = _diffusion_actor(ft_steps=1)
    with torch.no_grad():
        for p in actor.model.velocity.parameters():
            p.add_(0.1)  # "fine-tuned"
    path = save_lerobot_checkpoint(actor, tmp_path / "pretrained_model")
    loaded = DMPOPolicy.from_pretrained(str(path)).eval()
    assert loaded.config.frozen_chain_steps == 3 and loaded.frozen_model is not None
    obs = {"observation.state": torch.rand(5, 4)}
    noise = torch.randn(5, 4, 2)
    torch.manual_seed(3)
    ours = actor.policy.eval().predict_action_chunk(obs, noise=noise)
    torch.manual_seed(3)
    theirs = loaded.predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(theirs, ours, rtol=0, atol=0)


def _flow_actor(**kw) -> FPOActor:
    policy, pre, post = tiny_dmpo_policy(4, 2, generator="flow_matching", num_inference_steps=4, seed=0)
    return FPOActor(policy, preprocessor=pre, postprocessor=post, **kw)


@pytest.mark.parametrize("mode", ["mean", "per_draw"])
def test_fpo_ratio_is_one_unchanged_and_above_one_after_lowering_the_cfm_loss(mode):
    torch.manual_seed(0)
    actor = _flow_actor(num_draws=4)
    critic = make_dmpo_critic(actor, hidden_sizes=(16,))
    loss = FPOLoss(actor, critic, ratio_mode=mode, clip_epsilon=0.2)
    td = _with_advantage(actor(_obs(16)))
    assert td["fpo_eps"].shape == (16, 4, 4, 2) and td["fpo_cfm_loss"].shape == (16, 4)
    out = loss(td)
    assert float(out["mean_ratio"]) == 1.0 and float(out["clip_fraction"]) == 0.0
    # a few steps that lower the CFM loss of exactly these (chunk, tau, eps): the ratio must exceed 1
    opt = torch.optim.Adam(actor.model.parameters(), lr=1e-3)
    obs = {"observation.state": td["observation.state"].unsqueeze(1)}
    for _ in range(20):
        cfm = actor.cfm_losses(obs, td["fpo_chunk"], td["fpo_tau"], td["fpo_eps"]).mean()
        opt.zero_grad()
        cfm.backward()
        opt.step()
    assert cfm.item() < float(td["fpo_cfm_loss"].mean())
    out2 = loss(td)
    assert float(out2["mean_ratio"]) > 1.0
    assert float(out2["cfm_loss"]) < float(td["fpo_cfm_loss"].mean())


def test_fpo_summed_cfm_loss_scales_the_log_ratio_by_the_chunk_size():
    torch.manual_seed(0)
    actor = _flow_actor(num_draws=4)
    critic = make_dmpo_critic(actor, hidden_sizes=(16,))
    td = _with_advantage(actor(_obs(16)))
    with torch.no_grad():  # move the flow so that the ratio differs from 1
        for p in actor.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    lw = {red: FPOLoss(actor, critic, cfm_reduction=red)._log_weight(td, td["advantage"].shape)[0].detach()
          for red in ("mean", "sum")}
    d = td["fpo_chunk"][0].numel()  # horizon 4 x action_dim 2
    assert d == 8 and float(lw["mean"].abs().min()) > 0
    torch.testing.assert_close(lw["sum"], d * lw["mean"])
    with pytest.raises(ValueError, match="cfm_reduction='max'"):
        FPOLoss(actor, critic, cfm_reduction="max")
    with pytest.raises(ValueError, match="--fpo_cfm_reduction='max'"):
        FinetuneConfig(algo="fpo", fpo_cfm_reduction="max")


def test_set_keys_renames_every_key_of_every_loss():
    torch.manual_seed(0)
    dppo = _diffusion_actor()
    fpo = _flow_actor()
    policy, _, _ = tiny_dmpo_policy(4, 2, num_inference_steps=2, seed=0)
    dmpo = DMPOActor(policy)
    for actor, cls in ((dmpo, DMPOLoss), (dppo, DPPOLoss), (fpo, FPOLoss)):
        loss = cls(actor, make_dmpo_critic(actor, hidden_sizes=(8,)))
        names = [f for f in loss.tensor_keys.__dataclass_fields__]
        loss.set_keys(**{n: ("renamed", n) for n in names})
        for n in names:
            assert getattr(loss.tensor_keys, n) == ("renamed", n), (cls.__name__, n)
        for n in ("reward", "done", "terminated"):
            assert ("next", "renamed", n) in loss.in_keys, (cls.__name__, n)
        stored = ("noise", "chain") if cls is not FPOLoss else ("chunk", "tau", "eps", "cfm_loss")
        for n in (*stored, "action"):
            assert ("renamed", n) in loss.in_keys, (cls.__name__, n)
            if n != "action":  # the actor reads these back in get_dist / the ratio: renamed there too
                assert getattr(actor, f"{n}_key") == ("renamed", n)


def test_mismatched_checkpoint_and_algorithm_are_refused(tmp_path):
    policy, _, _ = tiny_dmpo_policy(4, 2, seed=0)  # a meanflow checkpoint
    with pytest.raises(ValueError, match=r"generator='meanflow'.*algo='dppo'.*algo='dmpo'"):
        DPPOActor(policy)
    with pytest.raises(ValueError, match=r"generator='meanflow'.*algo='fpo'"):
        FPOActor(policy)
    diff, pre, post = tiny_dmpo_policy(4, 2, generator="diffusion", num_inference_steps=4, seed=0)
    with pytest.raises(ValueError, match=r"generator='diffusion'.*algo='dmpo'.*algo='dppo'"):
        DMPOActor(diff)
    ckpt = tmp_path / "ckpt"
    for obj in (diff, pre, post):
        obj.save_pretrained(ckpt)
    with pytest.raises(ValueError, match="generator='diffusion'"):
        run(FinetuneConfig(checkpoint=str(ckpt), task="toy_reach", algo="fpo", output_dir=str(tmp_path / "o"),
                           progress=False))
    with pytest.raises(ValueError, match="--algo"):
        FinetuneConfig(algo="sac")


def _save(path: Path, **cfg) -> Path:
    policy, pre, post = tiny_dmpo_policy(4, 2, seed=0, **cfg)
    for obj in (policy, pre, post):
        obj.save_pretrained(path)
    return path


@pytest.mark.parametrize("algo", ["dppo", "fpo", "gaussian"])
def test_every_algorithm_lifts_the_toy_return(tmp_path, algo):
    gen = {"dppo": {"generator": "diffusion", "diffusion_train_steps": 20, "diffusion_sampler": "ddim"},
           "fpo": {"generator": "flow_matching"}}.get(algo)
    ckpt = str(_save(tmp_path / "bc", num_inference_steps=4, **gen)) if gen else ""
    extra = {"dppo": {"dppo_min_std": 0.3, "actor_lr": 3e-4}, "fpo": {"fpo_num_draws": 4, "actor_lr": 3e-4},
             "gaussian": {"actor_lr": 3e-4, "target_kl": None, "gaussian_norm_steps": 256}}[algo]
    cfg = FinetuneConfig(
        checkpoint=ckpt, task="toy_reach", algo=algo, output_dir=str(tmp_path / "out"), seed=0, num_envs=8,
        env_steps_per_batch=1024, minibatch_size=128, num_epochs=5, critic_lr=1e-3, reward_scale=0.1,
        critic_warmup_iters=1, eval_every=0, eval_episodes=10, save_every=0, progress=False,
        total_env_steps=10_240, **extra)
    summary = run(cfg)
    before, after = summary["initial_eval"]["eval_return"], summary["final_eval"]["eval_return"]
    print(f"{algo} toy_reach eval return: before {before:.2f} -> after {after:.2f}")
    assert after > before + 3.0, (before, after)
    assert Path(summary["checkpoint"], "model.safetensors").is_file()
    if algo == "gaussian":  # resumable like the others: the observation normalisation comes back with it
        summary2 = run(FinetuneConfig(**{**cfg.__dict__, "resume": True, "total_env_steps": 12_288}))
        assert summary2["env_steps"] > summary["env_steps"]
