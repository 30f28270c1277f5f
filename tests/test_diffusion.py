"""DDPM / DDIM generator: schedules, steps against hand-computed values and against diffusers' schedulers,
the policy with ``generator=diffusion``, and the one chain every sampler shares."""

import math

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.generative.chain import DiffusionChain, make_chain
from lerobot_dmpo.generative.diffusion import DiffusionSchedule, ddim_step, ddpm_loss, ddpm_step
from lerobot_dmpo.modeling_dmpo import DMPOPolicy

STATE = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,))}
ACT = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}


def test_schedules_match_their_definitions():
    lin = DiffusionSchedule(2, "linear")
    torch.testing.assert_close(lin.betas(), torch.tensor([1e-4, 0.02], dtype=torch.float64))
    torch.testing.assert_close(lin.alphas_cumprod(), torch.tensor([0.9999, 0.9999 * 0.98], dtype=torch.float64))
    cos = DiffusionSchedule(100)
    f = [math.cos((s / 100 + 0.008) / 1.008 * math.pi / 2) ** 2 for s in range(101)]
    # abar_s = f(s + 1) / f(0) wherever the 0.999 cap on beta is not hit (all but the last steps)
    torch.testing.assert_close(cos.alphas_cumprod()[:90], torch.tensor(f[1:91], dtype=torch.float64) / f[0])
    assert cos.betas().max() <= 0.999
    assert DiffusionSchedule(100).timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert DiffusionSchedule(100).timesteps(100)[:3] == [99, 98, 97]
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionSchedule(10).timesteps(11)
    with pytest.raises(ValueError, match="beta_schedule"):
        DiffusionSchedule(10, "quadratic")


def test_ddpm_and_ddim_steps_hand_computed():
    """T = 2 linear betas (1e-4, 0.02): abar = (0.9999, 0.979902); step s = 1 -> 0 with z = 1, eps = 0.5."""
    sch = DiffusionSchedule(2, "linear")
    z = torch.ones(1, 1, 1, dtype=torch.float64)
    eps = torch.full_like(z, 0.5)
    abar1, abar0 = 0.9999 * 0.98, 0.9999
    x0 = (1 - math.sqrt(1 - abar1) * 0.5) / math.sqrt(abar1)  # 0.9386...
    mean, std = ddpm_step(eps, z, sch, 1, 0, clip=None)
    beta = 1 - abar1 / abar0  # 0.02
    expected = math.sqrt(abar0) * beta / (1 - abar1) * x0 + math.sqrt(1 - beta) * (1 - abar0) / (1 - abar1)
    assert mean.item() == pytest.approx(expected, abs=1e-12)
    assert std == pytest.approx(math.sqrt((1 - abar0) / (1 - abar1) * beta), abs=1e-12)
    # last step (to the data): the mean is the predicted x0 and there is no noise
    mean0, std0 = ddpm_step(eps, z, sch, 0, -1, clip=None)
    assert mean0.item() == pytest.approx((1 - math.sqrt(1 - abar0) * 0.5) / math.sqrt(abar0), abs=1e-12)
    assert std0 == 0.0
    mean_ddim, std_ddim = ddim_step(eps, z, sch, 1, 0, clip=None, eta=0.0)
    assert std_ddim == 0.0
    assert mean_ddim.item() == pytest.approx(math.sqrt(abar0) * x0 + math.sqrt(1 - abar0) * 0.5, abs=1e-12)
    # the clip applies to x0: with clip 0.5 the DDIM mean uses x0 = 0.5
    mean_c, _ = ddim_step(eps, z, sch, 1, 0, clip=0.5)
    assert mean_c.item() == pytest.approx(math.sqrt(abar0) * 0.5 + math.sqrt(1 - abar0) * 0.5, abs=1e-12)


@pytest.mark.parametrize("kind", ["ddpm", "ddim"])
@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear"])
def test_steps_agree_with_diffusers(kind, schedule):
    """Our strided DDPM / DDIM steps equal diffusers' schedulers (as LeRobot's diffusion policy configures
    them: epsilon prediction, clip_sample, 'leading' spacing, fixed-small variance)."""
    from diffusers import DDIMScheduler, DDPMScheduler

    T, K = 100, 10
    cls = DDPMScheduler if kind == "ddpm" else DDIMScheduler
    ref = cls(num_train_timesteps=T, beta_schedule=schedule, clip_sample=True, clip_sample_range=1.0,
              prediction_type="epsilon", **({"variance_type": "fixed_small"} if kind == "ddpm" else {}),
              **({"set_alpha_to_one": True} if kind == "ddim" else {}))
    ref.set_timesteps(K)
    chain = DiffusionChain(K, DiffusionSchedule(T, schedule), kind=kind)
    assert chain.timesteps == [int(s) for s in ref.timesteps]
    g = torch.Generator().manual_seed(0)
    z = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    for k in range(K):
        eps = torch.randn(z.shape, generator=g, dtype=torch.float64)
        mean, std = chain.step(lambda z_, t_, r_, eps=eps: eps, z, k)
        s = chain.timesteps[k]
        if kind == "ddim":
            out = ref.step(eps, s, z, eta=0.0).prev_sample
            torch.testing.assert_close(mean, out, rtol=1e-5, atol=1e-5)  # diffusers keeps betas in float32
            assert std == 0.0
        else:
            out = ref.step(eps, s, z, generator=torch.Generator().manual_seed(k)).prev_sample
            n = torch.randn(z.shape, generator=torch.Generator().manual_seed(k), dtype=z.dtype)  # as diffusers draws it
            torch.testing.assert_close(mean + std * n, out, rtol=1e-5, atol=1e-5)
        z = mean


def test_ddpm_loss_is_epsilon_regression():
    sch = DiffusionSchedule(10)
    a = torch.rand(4, 3, 2) * 2 - 1
    e = torch.randn(4, 3, 2, generator=torch.Generator().manual_seed(1))
    s = torch.tensor([0, 3, 6, 9])
    abar = sch.alphas_cumprod().float()[s]

    def perfect(z, t, r):  # recovers the noise exactly from z when it knows a
        assert torch.equal(t, r) and torch.allclose(t, s.float() / 10)
        return (z - abar.sqrt()[:, None, None] * a) / (1 - abar).sqrt()[:, None, None]

    loss = ddpm_loss(perfect, a, sch, noise=e, timesteps=s)
    assert loss.shape == (4,) and loss.max() < 1e-8
    loss0 = ddpm_loss(lambda z, t, r: torch.zeros_like(z), a, sch, noise=e, timesteps=s)
    torch.testing.assert_close(loss0, e.pow(2).flatten(1).sum(1))


def test_diffusion_policy_trains_and_samples_with_both_samplers():
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu", generator="diffusion", n_obs_steps=1,
                     num_inference_steps=10, diffusion_sampler="ddim", hidden_dim=64, diffusion_train_steps=20,
                     use_ema=False, dispersive_variant="none")
    policy = DMPOPolicy(cfg)
    # one fixed target chunk per observation: the loss must fall and DDIM sampling must land near it
    obs = torch.rand(64, 5)
    target = torch.tanh(obs[:, :2]).unsqueeze(1).expand(64, cfg.horizon, 2).contiguous() * 0.8
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(300):
        loss, info = policy.forward({"observation.state": obs, "action": target})
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert "ddpm_loss" in info
    assert sum(losses[-20:]) / 20 < 0.3 * sum(losses[:20]) / 20
    policy.eval()
    with torch.no_grad():
        ddim = policy.predict_action_chunk({"observation.state": obs})
        policy.config.diffusion_sampler = "ddpm"
        policy.config.num_inference_steps = 20
        torch.manual_seed(1)
        ddpm = policy.predict_action_chunk({"observation.state": obs})
    assert ddim.shape == (64, cfg.horizon, 2) and ddim.abs().max() <= 1.0
    assert (ddim - target).pow(2).mean() < 0.02
    assert (ddpm - target).pow(2).mean() < 0.05


def test_diffusion_config_is_validated():
    with pytest.raises(ValueError, match="diffusion_sampler"):
        DMPOConfig(generator="diffusion", diffusion_sampler="euler")
    with pytest.raises(ValueError, match="num_inference_steps"):
        DMPOConfig(generator="diffusion", diffusion_train_steps=10, num_inference_steps=20)
    with pytest.raises(ValueError, match="ddim_eta"):
        DMPOConfig(generator="diffusion", ddim_eta=-1.0)
    with pytest.raises(ValueError, match="frozen_chain_steps"):
        DMPOConfig(num_inference_steps=2, frozen_chain_steps=2)


def test_one_chain_for_every_sampler_and_head_steps():
    """``make_chain`` serves all four samplers; ``head_u_fn`` runs the first steps only."""
    e = torch.randn(2, 3, 1, generator=torch.Generator().manual_seed(0))
    calls = []

    def u_a(z, t, r):
        calls.append("a")
        return torch.zeros_like(z)

    def u_b(z, t, r):
        calls.append("b")
        return torch.zeros_like(z)

    for kind in ("meanflow", "euler", "ddpm", "ddim"):
        calls.clear()
        chain = make_chain(kind, 4, schedule=DiffusionSchedule(8), clip=None)
        chain.mean_path(u_b, e, head_u_fn=u_a, head_steps=3)
        assert calls == ["a", "a", "a", "b"], kind
        assert chain.times.shape == (4,) and chain.times[0] > chain.times[-1]
    with pytest.raises(ValueError, match="DiffusionSchedule"):
        make_chain("ddim", 4)
