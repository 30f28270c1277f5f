"""One-step DMPO covers every mode of a multimodal conditional; an MSE regressor averages them.

Data: observation ``x ~ U(-1, 1)``; action ``(0.5 x, +-0.6) + N(0, 0.03^2)`` with a fair coin for
the sign, i.e. two well-separated modes per observation. Both models are the policy's own
``DMPOModel`` networks (same encoder and velocity MLP); the regressor is that network trained
with MSE on a zero input, so it has exactly the same size.
"""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOModel

STEPS = 1000
BATCH = 128


def _data(n, g):
    x = torch.rand(n, 1, generator=g) * 2 - 1
    sign = (torch.randint(0, 2, (n, 1), generator=g) * 2 - 1).float()
    a = torch.cat([0.5 * x, 0.6 * sign], dim=1) + 0.03 * torch.randn(n, 2, generator=g)
    return x, a[:, None, :]  # (n, 1), (n, horizon=1, 2)


def _model(dispersive="none"):
    cfg = DMPOConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (1,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        n_obs_steps=1, horizon=1, n_action_steps=1, hidden_dim=128, num_blocks=2, time_embed_dim=32, state_embed_dim=16,
        dispersive_variant=dispersive, use_ema=False, device="cpu",
    )
    return DMPOModel(cfg)


def test_one_step_dmpo_covers_both_modes_and_mse_regressor_does_not():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    dmpo, reg = _model("infonce_l2"), _model()  # DMPO with its default dispersive settings
    opt_d = torch.optim.Adam(dmpo.parameters(), lr=1e-3)
    opt_r = torch.optim.Adam(reg.parameters(), lr=1e-3)
    first = last = None
    for step in range(STEPS):
        x, a = _data(BATCH, g)
        loss, info = dmpo.compute_loss({"observation.state": x[:, None], "action": a})
        opt_d.zero_grad()
        loss.mean().backward()
        opt_d.step()
        mse = info["meanflow_mse"].item()
        first = mse if step == 0 else first
        last = mse if last is None else 0.98 * last + 0.02 * mse

        cond = reg.encode({"observation.state": x[:, None]})
        zeros = torch.zeros(BATCH)
        pred = reg.u(torch.zeros_like(a), zeros, zeros, cond)
        opt_r.zero_grad()
        (pred - a).pow(2).sum(dim=(1, 2)).mean().backward()
        opt_r.step()
    assert last < 0.7 * first  # the MeanFlow loss fell (the rest is the data's own spread)

    with torch.no_grad():
        x, _ = _data(2000, g)
        obs = {"observation.state": x[:, None]}
        noise = torch.randn(2000, 1, 2, generator=g)
        samples = dmpo.generate_actions(obs, noise=noise, num_steps=1)[:, 0]
        zeros = torch.zeros(2000)
        regressed = reg.u(torch.zeros(2000, 1, 2), zeros, zeros, reg.encode(obs))[:, 0]

    up = (samples[:, 1] > 0.4).float().mean().item()
    down = (samples[:, 1] < -0.4).float().mean().item()
    between = (samples[:, 1].abs() < 0.3).float().mean().item()
    print(f"DMPO one-step: upper mode {up:.3f}, lower mode {down:.3f}, between {between:.3f}")
    assert up > 0.3 and down > 0.3, (up, down)  # each mode gets a fair share
    assert between < 0.15
    # and the samples follow the observation (the x-coordinate of the mode centre)
    assert (samples[:, 0] - 0.5 * x[:, 0]).abs().mean() < 0.1

    reg_between = (regressed[:, 1].abs() < 0.3).float().mean().item()
    print(f"MSE regressor: between the modes {reg_between:.3f}")
    assert reg_between > 0.9  # the regressor collapses to the mean of the modes
