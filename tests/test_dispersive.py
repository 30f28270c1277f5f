"""Dispersive losses: closed forms, gradients, invariances, the self-pair pitfall."""

import math

import pytest
import torch

from lerobot_dmpo.generative.dispersive import DISPERSIVE_VARIANTS, FeatureCapture, dispersive_loss


def test_infonce_l2_closed_form_two_points():
    h = torch.tensor([[0.0, 0.0], [3.0, 4.0]])  # ||h0 - h1||^2 = 25, D = 2
    tau = 0.5
    expected = -25.0 / (2 * tau)  # log mean over the two ordered pairs of the same value
    torch.testing.assert_close(dispersive_loss(h, "infonce_l2", tau=tau), torch.tensor(expected))


def test_infonce_cosine_closed_form_two_points():
    h = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    tau = 0.5
    torch.testing.assert_close(dispersive_loss(h, "infonce_cosine", tau=tau), torch.tensor(math.cos(math.pi / 4) / tau))


def test_hinge_closed_form_two_points():
    h = torch.tensor([[0.0, 0.0], [0.5, 0.5]])  # per-dim distance sqrt(0.5 / 2) = 0.5
    torch.testing.assert_close(dispersive_loss(h, "hinge", margin=1.0), torch.tensor(0.25), atol=1e-6, rtol=0)
    far = torch.tensor([[0.0, 0.0], [5.0, 5.0]])
    assert dispersive_loss(far, "hinge", margin=1.0) == 0


def test_covariance_zero_for_decorrelated_features():
    h = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    assert dispersive_loss(h, "covariance").abs() < 1e-10
    correlated = torch.tensor([[1.0, 1.0], [2.0, 2.1], [3.0, 2.9], [4.0, 4.0]])
    assert dispersive_loss(correlated, "covariance") > 0.4


@pytest.mark.parametrize("variant", DISPERSIVE_VARIANTS)
def test_gradient_pushes_points_apart(variant):
    g = torch.Generator().manual_seed(0)
    h = (torch.randn(16, 8, generator=g) * 0.1).requires_grad_(True)
    opt = torch.optim.SGD([h], lr=0.5)
    spread0 = torch.pdist(h.detach()).mean()
    corr0 = torch.corrcoef(h.detach().T).fill_diagonal_(0).abs().mean()
    for _ in range(100):
        opt.zero_grad()
        dispersive_loss(h, variant, tau=0.5, margin=1.0).backward()
        opt.step()
    if variant == "covariance":  # decorrelates dimensions rather than growing distances
        assert torch.corrcoef(h.detach().T).fill_diagonal_(0).abs().mean() < 0.5 * corr0
    elif variant == "infonce_cosine":  # acts on angles: the mean pairwise cosine must fall
        hn = torch.nn.functional.normalize(h.detach(), dim=1)
        cos = (hn @ hn.T).fill_diagonal_(0).sum() / (16 * 15)
        hn0 = torch.nn.functional.normalize(torch.randn(16, 8, generator=torch.Generator().manual_seed(0)), dim=1)
        assert cos < (hn0 @ hn0.T).fill_diagonal_(0).sum() / (16 * 15) - 0.02
    else:
        assert torch.pdist(h.detach()).mean() > 1.5 * spread0


@pytest.mark.parametrize("variant", DISPERSIVE_VARIANTS)
def test_permutation_invariance(variant):
    h = torch.randn(10, 6, generator=torch.Generator().manual_seed(1))
    perm = torch.randperm(10, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(dispersive_loss(h, variant), dispersive_loss(h[perm], variant))


@pytest.mark.parametrize("variant", DISPERSIVE_VARIANTS)
def test_batch_of_one_is_zero_and_differentiable(variant):
    h = torch.randn(1, 4, requires_grad=True)
    loss = dispersive_loss(h, variant)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(h.grad, torch.zeros_like(h))


def test_self_pairs_do_not_dominate():
    """Regression for the masking pitfall: the loss and its gradient come from i != j pairs only.

    With self-pairs included (distance 0, the largest logit) the log-mean-exp is pinned near
    log(B / B^2) and the gradient through the real pairs shrinks by orders of magnitude.
    """
    b, d, tau = 32, 16, 0.5
    h = (torch.randn(b, d, generator=torch.Generator().manual_seed(0)) * 2.0).requires_grad_(True)
    loss = dispersive_loss(h, "infonce_l2", tau=tau)
    loss.backward()
    ours = h.grad.norm()

    d2 = torch.cdist(h, h).pow(2) / d
    off = ~torch.eye(b, dtype=torch.bool)
    reference = torch.logsumexp(-d2[off] / tau, 0) - math.log(b * (b - 1))
    torch.testing.assert_close(loss, reference)

    h2 = h.detach().clone().requires_grad_(True)
    d2b = torch.cdist(h2, h2).pow(2) / d
    with_self = torch.logsumexp((-d2b / tau).flatten(), 0) - math.log(b * b)  # the buggy variant
    with_self.backward()
    assert abs(with_self.item() + math.log(b)) < 0.05  # pinned by the B self-pairs
    assert loss.item() < with_self.item() - 3.0
    assert ours > 20 * h2.grad.norm()


def test_normalize_makes_loss_scale_invariant():
    h = torch.randn(12, 32, generator=torch.Generator().manual_seed(0))
    for variant in ("infonce_l2", "hinge"):
        a = dispersive_loss(h, variant, normalize=True)
        b = dispersive_loss(10 * h + 3, variant, normalize=True)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        assert not torch.allclose(dispersive_loss(h, variant), dispersive_loss(10 * h, variant))


def test_unknown_variant_names_the_choices():
    with pytest.raises(ValueError, match="infonce_l2"):
        dispersive_loss(torch.randn(4, 2), "triplet")


def test_feature_capture_only_inside_context():
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    cap = FeatureCapture([net[0], net[2]])
    x = torch.randn(5, 3)
    with cap.capture() as feats:
        y = net(x)
    assert [f.shape for f in feats] == [(5, 4), (5, 2)]
    torch.testing.assert_close(feats[1], y)
    assert not net[0]._forward_hooks and not net[2]._forward_hooks  # no cost outside
