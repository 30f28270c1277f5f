"""``lerobot-train --policy.type=dmpo`` end to end, as a subprocess on datasets written to disk.

The plugin must be found with no extra flags, the loss must fall, a LeRobot checkpoint must be
written, and it must reload (through ``DMPOPolicy.from_pretrained`` and LeRobot's own factory)
giving bit-identical actions for fixed noise.
"""

import json

import pytest
import torch
from conftest import lerobot_train, train_losses

from lerobot_dmpo.modeling_dmpo import DMPOPolicy

pytestmark = pytest.mark.integration


def _meanflow_losses(output: str) -> list[float]:
    import re

    return [float(x) for x in re.findall(r"meanflow_loss:([0-9.eE+-]+)", output)]


@pytest.fixture(scope="module")
def state_run(reach_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "state"
    proc = lerobot_train(reach_dataset, out, steps=200, extra=["--policy.hidden_dim=128"])
    return out, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def camera_run(reach_image_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "camera"
    proc = lerobot_train(reach_image_dataset, out, steps=100,
                         extra=["--policy.hidden_dim=64", "--policy.num_blocks=2", "--policy.vit_patch_size=8"])
    return out, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def diffusion_run(reach_dataset, tmp_path_factory):
    """``--policy.generator=diffusion`` and nothing about sampling: the checkpoint must act with diffusion's
    default steps, not MeanFlow's one (issue 39)."""
    out = tmp_path_factory.mktemp("train") / "diffusion"
    lerobot_train(reach_dataset, out, steps=20, extra=["--policy.generator=diffusion", "--policy.hidden_dim=64",
                                                       "--policy.num_blocks=1", "--log_freq=10"])
    return out / "checkpoints" / "last" / "pretrained_model"


def _check_run(out, log, min_drop):
    mf = _meanflow_losses(log)
    assert len(mf) >= 4, log[-3000:]
    assert mf[-1] < min_drop * mf[0], mf  # the MeanFlow loss falls
    assert len(train_losses(log)) == len(mf)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (ckpt / name).is_file(), name
    assert json.loads((ckpt / "config.json").read_text())["type"] == "dmpo"
    return ckpt


def _reload_and_compare(ckpt, obs, tmp_path):
    policy = DMPOPolicy.from_pretrained(ckpt).eval()
    noise = torch.randn(2, policy.config.horizon, 2, generator=torch.Generator().manual_seed(0))
    a1 = policy.predict_action_chunk(obs, noise=noise)
    policy.save_pretrained(tmp_path / "again")
    again = DMPOPolicy.from_pretrained(tmp_path / "again").eval()
    a2 = again.predict_action_chunk(obs, noise=noise)
    assert torch.equal(a1, a2)
    for (k, v1), v2 in zip(policy.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(v1, v2), k
    # different noise gives different actions (the policy is stochastic, not a constant)
    a3 = policy.predict_action_chunk(obs, noise=noise + 1.0)
    assert not torch.allclose(a1, a3)
    return policy


def test_state_only_training(state_run, tmp_path):
    out, log = state_run
    ckpt = _check_run(out, log, min_drop=0.6)
    obs = {"observation.state": torch.rand(2, 6) * 2 - 1}
    _reload_and_compare(ckpt, obs, tmp_path)


def test_camera_training(camera_run, tmp_path):
    out, log = camera_run
    ckpt = _check_run(out, log, min_drop=0.8)
    obs = {"observation.state": torch.rand(2, 6) * 2 - 1, "observation.images.top": torch.rand(2, 3, 32, 32)}
    policy = _reload_and_compare(ckpt, obs, tmp_path)
    assert "observation.images.top" in policy.config.image_features


def test_checkpoint_loads_through_lerobot_factory_with_processors(state_run, reach_dataset):
    """The way lerobot-eval loads it: make_policy + make_pre_post_processors from the checkpoint."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    out, _ = state_run
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    ds = LeRobotDataset("local/reach", root=reach_dataset)
    policy = make_policy(cfg, ds_meta=ds.meta).eval()
    assert isinstance(policy, DMPOPolicy)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    frame = ds[0]
    obs = pre({"observation.state": frame["observation.state"]})
    assert obs["observation.state"].abs().max() <= 1.0 + 1e-5  # min-max normalised
    action = post(policy.select_action(obs))
    assert action.shape == (1, 2)
    lo, hi = ds.meta.stats["action"]["min"], ds.meta.stats["action"]["max"]
    assert torch.all(action >= torch.as_tensor(lo) - 1e-4) and torch.all(action <= torch.as_tensor(hi) + 1e-4)


def test_a_diffusion_checkpoint_from_lerobot_train_acts_with_the_generators_default_steps(diffusion_run,
                                                                                          reach_dataset):
    """Loaded the way ``lerobot-eval`` loads it, the checkpoint runs 10 network evaluations (DDPM) per
    chunk; a ``--policy.num_inference_steps=1`` given at evaluation is respected."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_dmpo.configuration_dmpo import DEFAULT_INFERENCE_STEPS

    saved = json.loads((diffusion_run / "config.json").read_text())
    assert saved["generator"] == "diffusion" and saved["diffusion_sampler"] == "ddpm"
    assert saved["num_inference_steps"] == DEFAULT_INFERENCE_STEPS["diffusion"] == 10
    ds = LeRobotDataset("local/reach", root=reach_dataset)
    for overrides, steps in (([], 10), (["--num_inference_steps=1"], 1)):
        cfg = PreTrainedConfig.from_pretrained(diffusion_run, cli_overrides=overrides)
        cfg.pretrained_path = diffusion_run
        policy = make_policy(cfg, ds_meta=ds.meta).eval()
        assert isinstance(policy, DMPOPolicy) and policy.config.num_inference_steps == steps
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(diffusion_run))
        calls = []  # calls of the network it acts with (the EMA copy) for the first chunk
        hook = policy.inference_model.velocity.register_forward_hook(lambda *_, calls=calls: calls.append(1))
        action = post(policy.select_action(pre({"observation.state": ds[0]["observation.state"]})))
        hook.remove()
        assert action.shape == (1, 2) and torch.isfinite(action).all()
        assert len(calls) == steps, (overrides, len(calls))
