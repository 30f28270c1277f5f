"""MeanFlow maths: the identity, its two targets, the loss and the samplers."""

import pytest
import torch

from lerobot_dmpo.generative.chain import make_chain
from lerobot_dmpo.generative.flow import flow_matching_loss
from lerobot_dmpo.generative.meanflow import (
    MeanFlowLossConfig,
    adaptive_weighted_loss,
    interpolate,
    meanflow_loss,
    meanflow_target,
    sample_times,
)
from lerobot_dmpo.nn.velocity import ResidualMLPVelocity


def _net(dtype=torch.float32, seed=0):
    torch.manual_seed(seed)
    net = ResidualMLPVelocity(horizon=4, action_dim=3, cond_dim=5, hidden_dim=32, num_blocks=2, time_embed_dim=16)
    # FiLM layers start at zero; randomise them so every input path is exercised.
    for p in net.parameters():
        p.data.normal_(0, 0.3)
    return net.to(dtype)


def _batch(b=8, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(b, 4, 3, generator=g, dtype=dtype)
    e = torch.randn(b, 4, 3, generator=g, dtype=dtype)
    cond = torch.randn(b, 5, generator=g, dtype=dtype)
    t = torch.rand(b, generator=g, dtype=dtype) * 0.8 + 0.1
    r = t * torch.rand(b, generator=g, dtype=dtype)
    return a, e, cond, t, r


def test_interpolation_endpoints_and_velocity():
    a, e, _, _, _ = _batch()
    assert torch.equal(interpolate(a, e, torch.zeros(8)), a)
    assert torch.equal(interpolate(a, e, torch.ones(8)), e)
    t = torch.full((8,), 0.3, dtype=torch.float64)
    a64, e64 = a.double(), e.double()
    dz = (interpolate(a64, e64, t + 1e-6) - interpolate(a64, e64, t - 1e-6)) / 2e-6
    torch.testing.assert_close(dz, e64 - a64)


def test_time_sampler_orders_and_mixes():
    cfg = MeanFlowLossConfig(flow_ratio=0.25)
    t, r = sample_times(20000, cfg, generator=torch.Generator().manual_seed(0))
    assert torch.all(r <= t) and torch.all(t <= 1) and torch.all(r >= 0)
    frac_equal = (t == r).float().mean().item()
    assert abs(frac_equal - 0.25) < 0.02
    assert (t - r).max() > 0.5  # the remaining pairs really span intervals


def test_jvp_and_finite_difference_targets_agree_float64():
    net = _net(torch.float64)
    a, e, cond, t, r = _batch(dtype=torch.float64)
    z, v = interpolate(a, e, t), e - a

    def u_fn(z_, t_, r_):
        return net(z_, t_, r_, cond)

    u_j, tgt_j, _ = meanflow_target(u_fn, z, t, r, v, method="jvp")
    u_f, tgt_f, _ = meanflow_target(u_fn, z, t, r, v, method="finite_difference", fd_eps=1e-5)
    torch.testing.assert_close(u_j, u_f, rtol=0, atol=1e-12)
    torch.testing.assert_close(tgt_j, tgt_f, rtol=1e-6, atol=1e-7)
    # and the target really contains the derivative term (it is not just v)
    assert (tgt_j - v).abs().max() > 1e-2


def test_jvp_matches_autograd_total_derivative():
    """du/dt along (v, 1, 0) equals the chain rule written out with autograd."""
    net = _net(torch.float64)
    a, e, cond, t, r = _batch(b=3, dtype=torch.float64)
    z, v = interpolate(a, e, t), e - a
    _, tgt, _ = meanflow_target(lambda z_, t_, r_: net(z_, t_, r_, cond), z, t, r, v)
    jac_z, jac_t, _ = torch.autograd.functional.jacobian(lambda z_, t_, r_: net(z_, t_, r_, cond), (z, t, r))
    dudt = torch.einsum("bhaczd,czd->bha", jac_z, v) + torch.einsum("bhac,c->bha", jac_t, torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(tgt, v - (t - r)[:, None, None] * dudt)


def test_constant_velocity_field_target_is_v_and_one_step_is_exact():
    a, e, _, t, r = _batch(dtype=torch.float64)
    v = e - a

    def u_const(z_, t_, r_):  # the true field of the straight path from e to a: constant v
        return (z_ - interpolate(a, e, t_)) * 0 + v

    for method in ("jvp", "finite_difference"):
        _, tgt, _ = meanflow_target(u_const, interpolate(a, e, t), t, r, v, method=method)
        torch.testing.assert_close(tgt, v)
    torch.testing.assert_close(make_chain("meanflow", 1, clip=None).sample(u_const, e), a)
    torch.testing.assert_close(make_chain("meanflow", 5, clip=None).sample(u_const, e), a)


def test_r_equals_t_reduces_to_flow_matching():
    net = _net()
    a, e, cond, t, _ = _batch()

    def u_fn(z_, t_, r_):
        return net(z_, t_, r_, cond)

    cfg = MeanFlowLossConfig(adaptive_p=0.0)
    mf = meanflow_loss(u_fn, a, cfg, noise=e, t=t, r=t.clone())
    fm = flow_matching_loss(u_fn, a, cfg, noise=e, t=t)
    torch.testing.assert_close(mf.loss, fm)
    torch.testing.assert_close(mf.fm_mse, fm.mean())


def test_k_step_with_k_one_equals_one_step_and_euler_k1():
    net = _net()
    _, e, cond, _, _ = _batch()

    def u_fn(z_, t_, r_):
        return net(z_, t_, r_, cond)

    one = e - u_fn(e, torch.ones(8), torch.zeros(8))
    torch.testing.assert_close(make_chain("meanflow", 1, clip=None).sample(u_fn, e), one, rtol=0, atol=0)
    # K-step uses the jump sizes t_k - t_{k+1} and clamps to the action range
    out = make_chain("meanflow", 3, clip=1.0).sample(u_fn, e)
    assert out.abs().max() <= 1.0
    assert not torch.allclose(make_chain("meanflow", 3, clip=None).sample(u_fn, e), one)
    # flow matching with one Euler step uses u(e, 1, 1) (h = 0), not the average velocity
    torch.testing.assert_close(make_chain("euler", 1, clip=None).sample(u_fn, e), e - u_fn(e, torch.ones(8), torch.ones(8)))


def test_target_is_stop_gradient():
    net = _net()
    a, e, cond, t, r = _batch()
    z, v = interpolate(a, e, t), e - a
    for method in ("jvp", "finite_difference"):
        u, tgt, _ = meanflow_target(lambda z_, t_, r_: net(z_, t_, r_, cond), z, t, r, v, method=method)
        assert u.requires_grad and not tgt.requires_grad
        # the gradient of the loss is exactly the gradient of <sg(2 (u - tgt)), u>
        net.zero_grad()
        (u - tgt).pow(2).sum().backward()
        g_loss = [p.grad.clone() for p in net.parameters()]
        net.zero_grad()
        u2, _, _ = meanflow_target(lambda z_, t_, r_: net(z_, t_, r_, cond), z, t, r, v, method=method)
        (u2 * (2 * (u2 - tgt)).detach()).sum().backward()
        for g1, p in zip(g_loss, net.parameters(), strict=True):
            torch.testing.assert_close(g1, p.grad)


def test_adaptive_weight():
    pred = torch.tensor([[1.0, 1.0], [0.0, 0.1]])
    tgt = torch.zeros(2, 2)
    err = torch.tensor([2.0, 0.01])
    torch.testing.assert_close(adaptive_weighted_loss(pred, tgt, p=0.0), err)
    torch.testing.assert_close(adaptive_weighted_loss(pred, tgt, p=0.5, c=1e-3), err / (err + 1e-3).sqrt())
    # the weight carries no gradient: d/dpred = 2 (pred - tgt) * w
    pred.requires_grad_(True)
    adaptive_weighted_loss(pred, tgt, p=1.0, c=1e-3).sum().backward()
    torch.testing.assert_close(pred.grad, 2 * pred.detach() / (err + 1e-3)[:, None])


def test_seeded_runs_are_bit_identical():
    def run():
        net = _net(seed=3)
        a, _, cond, _, _ = _batch()
        out = meanflow_loss(lambda z, t, r: net(z, t, r, cond), a, MeanFlowLossConfig(),
                            generator=torch.Generator().manual_seed(7))
        out.loss.sum().backward()
        return out.loss.detach(), [p.grad for p in net.parameters()]

    (l1, g1), (l2, g2) = run(), run()
    assert torch.equal(l1, l2)
    assert all(torch.equal(x, y) for x, y in zip(g1, g2, strict=True))


def test_loss_has_aux_from_jvp_primal_with_gradients():
    net = _net()
    a, _, cond, _, _ = _batch()

    def u_fn(z, t, r):
        u = net(z, t, r, cond)
        return u, [u.flatten(1)[:, :2] * 2]

    for method in ("jvp", "finite_difference"):
        out = meanflow_loss(u_fn, a, MeanFlowLossConfig(target_method=method), has_aux=True,
                            generator=torch.Generator().manual_seed(0))
        (feat,) = out.aux
        assert feat.shape == (8, 2) and feat.requires_grad
        net.zero_grad()
        feat.sum().backward()
        assert sum(p.grad.abs().sum() for p in net.parameters() if p.grad is not None) > 0


@pytest.mark.parametrize(
    "kwargs, field",
    [({"time_sampler": "beta"}, "time_sampler"), ({"target_method": "autodiff"}, "target_method"),
     ({"flow_ratio": 1.5}, "flow_ratio")],
)
def test_config_rejects_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MeanFlowLossConfig(**kwargs)


def test_finite_difference_target_with_dropout_uses_one_mask():
    """With dropout in training mode the three finite-difference calls share one mask, so the target
    agrees with the exact JVP target computed under the same mask (same RNG state)."""
    torch.manual_seed(0)
    net = ResidualMLPVelocity(horizon=4, action_dim=3, cond_dim=5, hidden_dim=32, num_blocks=2, time_embed_dim=16,
                              dropout=0.1).double().train()
    for p in net.parameters():
        p.data.normal_(0, 0.3)
    a, e, cond, t, r = _batch(dtype=torch.float64)
    z, v = interpolate(a, e, t), e - a

    def u_fn(z_, t_, r_):
        return net(z_, t_, r_, cond)

    torch.manual_seed(5)
    _, tgt_fd, _ = meanflow_target(u_fn, z, t, r, v, method="finite_difference", fd_eps=1e-5)
    torch.manual_seed(5)
    _, tgt_jvp, _ = meanflow_target(u_fn, z, t, r, v, method="jvp")
    torch.testing.assert_close(tgt_fd, tgt_jvp, rtol=1e-5, atol=1e-6)
    # the masks really differ between seeds (dropout is active), so the agreement is not trivial
    torch.manual_seed(6)
    _, tgt_other, _ = meanflow_target(u_fn, z, t, r, v, method="jvp")
    assert (tgt_other - tgt_jvp).abs().max() > 1e-2


def test_one_step_fraction_trains_the_one_jump_query():
    cfg = MeanFlowLossConfig(flow_ratio=0.5, one_step_fraction=0.25)
    t, r = sample_times(20000, cfg, generator=torch.Generator().manual_seed(0))
    one = (t == 1) & (r == 0)
    assert abs(one.float().mean().item() - 0.25) < 0.02
    assert abs((t == r).float().mean().item() - 0.5) < 0.02
    assert not ((t == r) & one).any()
    # without it the one-jump interval is essentially never drawn (the reason the field exists)
    t0, r0 = sample_times(20000, MeanFlowLossConfig(), generator=torch.Generator().manual_seed(0))
    assert ((t0 - r0) > 0.9).float().mean().item() < 2e-3
    with pytest.raises(ValueError, match="one_step_fraction"):
        MeanFlowLossConfig(flow_ratio=0.8, one_step_fraction=0.3)


def test_uniform_interval_and_mixture_samplers_cover_long_jumps():
    g = torch.Generator().manual_seed(0)
    t, r = sample_times(40000, MeanFlowLossConfig(time_sampler="uniform_interval", flow_ratio=0.0), generator=g)
    assert torch.all((r >= 0) & (r <= t) & (t <= 1))
    h = t - r
    # h ~ U(0, 1): its deciles are evenly spaced, long jumps included
    torch.testing.assert_close(torch.quantile(h, torch.tensor([0.1, 0.5, 0.9])), torch.tensor([0.1, 0.5, 0.9]),
                               atol=0.01, rtol=0)
    mix = MeanFlowLossConfig(uniform_time_fraction=0.5, flow_ratio=0.0)
    t_mix, _ = sample_times(40000, mix, generator=torch.Generator().manual_seed(0))
    t_ln, _ = sample_times(40000, MeanFlowLossConfig(flow_ratio=0.0), generator=torch.Generator().manual_seed(0))
    # half the batch uniform: far more samples with t near 1 (where the one-step jump starts)
    assert (t_mix > 0.9).float().mean() > 5 * (t_ln > 0.9).float().mean()
    with pytest.raises(ValueError, match="uniform_time_fraction"):
        MeanFlowLossConfig(time_sampler="uniform", uniform_time_fraction=0.5)
