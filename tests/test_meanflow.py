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


# -- the row-wise path: du/dt only on the rows with r != t ------------------------------------------


def _dropout_net(p: float):
    torch.manual_seed(0)
    net = ResidualMLPVelocity(horizon=4, action_dim=3, cond_dim=5, hidden_dim=32, num_blocks=2, time_embed_dim=16,
                              dropout=p).double().train()
    for q in net.parameters():
        q.data.normal_(0, 0.3)
    return net


def _mixed_batch(b=16):
    """Half the rows r = t (flow-matching pairs), one the one-step query (1, 0), the rest intervals."""
    a, e, cond, t, r = _batch(b=b, dtype=torch.float64)
    r = torch.where(torch.arange(b) % 2 == 0, t, r)
    t[1], r[1] = 1.0, 0.0
    return a, e, cond, t, r


def _old_forward(net, z, t, r, cond):
    """The velocity network's forward as it was written before the tangent pass (the whole-module calls)."""
    c = net.cond_mlp(torch.cat([net.t_embed(t), net.h_embed(t - r), cond], dim=-1))
    x = net.in_proj(torch.cat([z.flatten(1), c], dim=-1))
    for block in net.blocks:
        scale, shift = block.film(c).chunk(2, dim=-1)
        x = x + block.mlp(block.norm(x) * (1 + scale) + shift)
    return net.out_proj(net.out_norm(x)).view(z.shape[0], net.horizon, net.action_dim)


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_velocity_forward_is_bitwise_the_module_composition(dropout):
    """The explicit dropout mask draws what nn.Dropout drew: same outputs, bit for bit, same RNG after."""
    net = _dropout_net(dropout).float()
    a, e, cond, t, r = (x.float() for x in _mixed_batch())
    z = interpolate(a, e, t)
    torch.manual_seed(3)
    new = net(z, t, r, cond)
    after_new = torch.get_rng_state()
    torch.manual_seed(3)
    old = _old_forward(net, z, t, r, cond)
    assert torch.equal(new, old) and torch.equal(after_new, torch.get_rng_state())


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_network_tangent_pass_equals_torch_func_jvp(dropout):
    """du on a subset of rows along a general tangent (dz, dt, dr) = forward-mode autodiff, the mask shared."""
    net = _dropout_net(dropout)
    a, e, cond, t, r = _mixed_batch()
    z = interpolate(a, e, t)
    g = torch.Generator().manual_seed(4)
    dz, dt, dr = torch.randn(z.shape, generator=g, dtype=z.dtype), torch.randn(16, generator=g, dtype=z.dtype), \
        torch.randn(16, generator=g, dtype=z.dtype)
    torch.manual_seed(5)
    u_ref, du_ref = torch.func.jvp(lambda z_, t_, r_: net(z_, t_, r_, cond), (z, t, r), (dz, dt, dr))
    for rows in (torch.tensor([0, 3, 4, 9, 15]), torch.arange(16), torch.zeros(0, dtype=torch.long)):
        torch.manual_seed(5)
        u, du = net(z, t, r, cond, (rows, dz[rows], dt[rows], dr[rows]))
        assert du.shape == (len(rows), 4, 3) and not du.requires_grad and u.requires_grad
        torch.testing.assert_close(u, u_ref, rtol=0, atol=1e-12)
        torch.testing.assert_close(du, du_ref[rows], rtol=0, atol=1e-10)
    assert du_ref.abs().max() > 1e-1
    if dropout:  # the mask is active: another seed changes the derivative
        torch.manual_seed(6)
        _, du_other = net(z, t, r, cond, (torch.arange(16), dz, dt, dr))
        assert (du_other - du_ref).abs().max() > 1e-2


@pytest.mark.parametrize("has_aux", [False, True], ids=["plain", "hooked-features"])
@pytest.mark.parametrize("dropout", [0.0, 0.2])
@pytest.mark.parametrize("method", ["jvp", "finite_difference"])
def test_rowwise_loss_and_gradients_equal_the_whole_batch_path(method, dropout, has_aux):
    """The loss with ``cond`` (du/dt only where r != t, one primal pass) has the loss and the gradients
    (parameters and conditioning) of the whole-batch path, in float64 with the same seed: the primal
    draws the same dropout masks on both paths, so the comparison is row for row."""
    from lerobot_dmpo.generative.dispersive import FeatureCapture, dispersive_loss

    net = _dropout_net(dropout)
    a, e, cond, t, r = _mixed_batch()
    cfg = MeanFlowLossConfig(target_method=method, fd_eps=1e-5)
    cap = FeatureCapture([net.blocks[1]])

    def with_aux(call):
        if not has_aux:
            return call()
        with cap.capture() as feats:
            out = call()
        return out, list(feats)

    def run(rowwise: bool, seed: int = 5):
        net.zero_grad()
        c = cond.clone().requires_grad_(True)
        torch.manual_seed(seed)
        if rowwise:
            u_fn = lambda z_, t_, r_, c_, tangent=None: with_aux(lambda: net(z_, t_, r_, c_, tangent))  # noqa: E731
            out = meanflow_loss(u_fn, a, cfg, noise=e, t=t, r=r, has_aux=has_aux, cond=c)
        else:
            u_fn = lambda z_, t_, r_: with_aux(lambda: net(z_, t_, r_, c))  # noqa: E731
            out = meanflow_loss(u_fn, a, cfg, noise=e, t=t, r=r, has_aux=has_aux)
        total = out.loss.sum() + (dispersive_loss(out.aux[0], "infonce_l2") if has_aux else 0.0)
        total.backward()
        return out.loss.detach(), [p.grad.clone() for p in net.parameters()] + [c.grad], out

    loss, grads, out = run(rowwise=True)
    loss_ref, grads_ref, out_ref = run(rowwise=False)
    torch.testing.assert_close(loss, loss_ref, rtol=0, atol=1e-6)
    assert max((g - g_ref).abs().max().item() for g, g_ref in zip(grads, grads_ref, strict=True)) <= 1e-6
    if has_aux:
        assert out.aux[0].shape == (16, 32)
        torch.testing.assert_close(out.aux[0], out_ref.aux[0], rtol=0, atol=1e-12)
    # not trivially equal: the r != t rows' target holds the derivative term, and dropout is active
    assert loss.abs().max() > 1e-1 and max(g.abs().max().item() for g in grads) > 1e-1
    z, v = interpolate(a, e, t), e - a
    _, tgt, _ = meanflow_target(lambda z_, t_, r_, c_, tangent=None: net(z_, t_, r_, c_, tangent), z, t, r, v,
                                method=method, fd_eps=1e-5, cond=cond)
    assert torch.equal(tgt[t == r], v[t == r]) and (tgt[t != r] - v[t != r]).abs().max() > 1e-2
    if dropout:
        assert (run(rowwise=True, seed=6)[0] - loss).abs().max() > 1e-2


def test_rowwise_finite_difference_evaluates_only_the_interval_rows():
    """Without random layers the two shifts run once, on the r != t rows only; with dropout on the whole
    batch from the primal's RNG state (each row's mask repeated)."""
    a, e, cond, t, r = _mixed_batch()
    z, v = interpolate(a, e, t), e - a
    for dropout, expected in ((0.0, [16, 2 * int((t != r).sum())]), (0.2, [16, 16, 16])):
        net = _dropout_net(dropout)
        sizes = []

        def u_fn(z_, t_, r_, c_, tangent=None, net=net, sizes=sizes):
            sizes.append(z_.shape[0])
            return net(z_, t_, r_, c_, tangent)

        torch.manual_seed(0)
        meanflow_target(u_fn, z, t, r, v, method="finite_difference", cond=cond)
        assert sizes == expected
        sizes.clear()
        meanflow_target(u_fn, z, t, r, v, method="jvp", cond=cond)
        assert sizes == [16]  # one pass: the tangent rides along the primal


def test_rowwise_target_with_no_interval_rows_is_v():
    net = _dropout_net(0.0)
    a, e, cond, t, _ = _mixed_batch()
    z, v = interpolate(a, e, t), e - a
    for method in ("jvp", "finite_difference"):
        u, tgt, _ = meanflow_target(lambda z_, t_, r_, c_, tangent=None: net(z_, t_, r_, c_, tangent), z, t, t, v,
                                    method=method, cond=cond)
        assert torch.equal(tgt, v) and u.requires_grad
