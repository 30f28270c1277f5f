"""The checks LeRobot runs on its built-in policies (tests/policies/), applied to ``dmpo``."""

import dataclasses
import inspect

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOPolicy

ACT = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
STATE = {"observation.state": PolicyFeature(FeatureType.STATE, (6,))}


def _camera(size: int) -> dict:
    return {"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, size, size))}


def _batch(cfg: DMPOConfig, b: int = 4, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    out = {"action": torch.rand(b, cfg.horizon, 2, generator=g) * 2 - 1}
    for k, ft in cfg.input_features.items():
        out[k] = torch.rand(b, cfg.n_obs_steps, *ft.shape, generator=g)
    return out


def test_registry_name_and_config_annotation():
    assert get_policy_class("dmpo") is DMPOPolicy and DMPOPolicy.name == "dmpo"
    # LeRobot reads the annotation itself: a postponed (string) annotation fails its check
    assert inspect.signature(DMPOPolicy.__init__).parameters["config"].annotation is DMPOConfig
    assert DMPOPolicy.config_class is DMPOConfig


def test_defaults_construct():
    """The defaults build a policy whose shapes follow the features and whose config keeps the defaults."""
    cfg = DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu")
    policy = DMPOPolicy(cfg)
    assert policy.config is cfg and cfg.generator == "meanflow" and cfg.num_inference_steps == 1
    assert policy.model.action_dim == ACT["action"].shape[0]
    assert sum(p.numel() for p in policy.parameters() if p.requires_grad) > 0
    policy.eval()
    chunk = policy.predict_action_chunk({"observation.state": torch.zeros(2, cfg.n_obs_steps, STATE["observation.state"].shape[0])})
    assert chunk.shape == (2, cfg.horizon, ACT["action"].shape[0]) and torch.isfinite(chunk).all()


@pytest.mark.parametrize("size", [84, 96, 64, 32])
def test_common_image_sizes_work_with_the_default_config(size):
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features={**STATE, **_camera(size)}, output_features=dict(ACT), device="cpu")
    policy = DMPOPolicy(cfg)
    loss, _ = policy(_batch(cfg))
    loss.backward()
    assert torch.isfinite(loss)
    vit = policy.model.encoder.image_encoders["observation__images__top"]
    assert vit.num_patches == (-(-size // cfg.vit_patch_size)) ** 2  # ceil(size / patch) squared
    policy.eval()
    obs = {"observation.state": torch.rand(1, 6), "observation.images.top": torch.rand(1, 3, size, size)}
    assert policy.select_action(obs).shape == (1, 2)


@pytest.mark.parametrize("stem", ["strided", "patchify"])
@pytest.mark.parametrize("size", [84, 96, 64])
def test_every_vit_stem_makes_the_same_patch_grid_and_trains(stem, size):
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features={**STATE, **_camera(size)}, output_features=dict(ACT), device="cpu",
                     vit_stem=stem, hidden_dim=32, num_blocks=1)
    policy = DMPOPolicy(cfg)
    vit = policy.model.encoder.image_encoders["observation__images__top"]
    images = torch.rand(3, 3, size, size)
    grid = -(-size // cfg.vit_patch_size)
    padded = torch.nn.functional.pad(images, (0, vit.pad_w, 0, vit.pad_h), mode="replicate")
    assert vit.stem(padded).shape == (3, cfg.vit_width, grid, grid)  # the default stem's token grid
    loss, _ = policy(_batch(cfg))
    loss.backward()
    assert torch.isfinite(loss)
    stem_grads = [p.grad for p in vit.stem.parameters()]
    assert stem_grads and all(g is not None and g.abs().sum() > 0 for g in stem_grads)


def test_vit_stem_refuses_an_unknown_kind_and_an_odd_patch_for_strided():
    with pytest.raises(ValueError, match="vit_stem"):
        DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu", vit_stem="resnet")
    with pytest.raises(ValueError, match="`vit_stem`='strided' needs an even `vit_patch_size`"):
        DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu", vit_stem="strided",
                   vit_patch_size=7)


def _clone(batch: dict) -> dict:
    return {k: v.clone() for k, v in batch.items()}


@pytest.mark.parametrize("n_obs_steps", [1, 2])
def test_forward_and_select_action_leave_the_input_batch_unchanged(n_obs_steps):
    cfg = DMPOConfig(input_features={**STATE, **_camera(84)}, output_features=dict(ACT), device="cpu",
                     n_obs_steps=n_obs_steps, horizon=8, n_action_steps=4, hidden_dim=32, num_blocks=1)
    policy = DMPOPolicy(cfg)
    batch = _batch(cfg)
    before = _clone(batch)
    policy(batch)
    assert batch.keys() == before.keys()
    assert all(torch.equal(batch[k], before[k]) for k in batch)
    policy.eval()
    obs = {"observation.state": torch.rand(2, 6), "observation.images.top": torch.rand(2, 3, 84, 84)}
    before = _clone(obs)
    for _ in range(5):
        policy.select_action(obs)
    assert obs.keys() == before.keys() and all(torch.equal(obs[k], before[k]) for k in obs)


VARIANTS = {
    "default": {},
    "flow_matching": {"generator": "flow_matching", "num_inference_steps": 4},
    "dispersive_all_layers": {"dispersive_layer": "all", "dispersive_variant": "hinge"},
    "no_ema": {"use_ema": False},
    "obs_history_2": {"n_obs_steps": 2, "horizon": 10},
    "camera_84": {"inputs": {**STATE, **_camera(84)}},
    "camera_84_patchify": {"inputs": {**STATE, **_camera(84)}, "vit_stem": "patchify"},
    "camera_64_strided": {"inputs": {**STATE, **_camera(64)}, "vit_stem": "strided"},
    "one_step_fraction_fd_dropout": {"one_step_fraction": 0.25, "target_method": "finite_difference",
                                     "dropout": 0.1},
    "critics_best_of_3": {"num_critics": 2, "critic_hidden_dims": [16], "num_action_candidates": 3},
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_save_load_round_trip_is_exact_for_every_variant(variant, tmp_path):
    kwargs = dict(VARIANTS[variant])
    inputs = kwargs.pop("inputs", STATE)
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features=dict(inputs), output_features=dict(ACT), device="cpu", hidden_dim=32,
                     num_blocks=2, **kwargs)
    policy = DMPOPolicy(cfg)
    loss, _ = policy(_batch(cfg))
    loss.backward()
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    policy.update()
    policy.save_pretrained(tmp_path)
    loaded = DMPOPolicy.from_pretrained(tmp_path)
    assert dataclasses.replace(loaded.config, pretrained_path=None) == policy.config
    sd1, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd1.keys() == sd2.keys() and all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    batch = _batch(cfg, b=3, seed=1)
    obs = {k: v for k, v in batch.items() if k != "action"}
    k = cfg.num_action_candidates
    shape = (3, cfg.horizon, 2) if k == 1 else (k, 3, cfg.horizon, 2)  # best-of-K: noise of every candidate
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(2))
    a1 = policy.eval().predict_action_chunk(obs, noise=noise)
    a2 = loaded.eval().predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)


def test_ema_copy_acts_with_the_live_config():
    """Changing ``policy.config`` at run time changes how the (EMA) policy acts."""
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu", hidden_dim=32)
    policy = DMPOPolicy(cfg).eval()
    with torch.no_grad():
        for p in policy.ema_model.parameters():
            p.normal_(0, 0.3)
    assert policy.ema_model.config is policy.config
    obs = {"observation.state": torch.rand(2, 6)}
    noise = torch.randn(2, cfg.horizon, 2, generator=torch.Generator().manual_seed(0))
    one = policy.predict_action_chunk(obs, noise=noise)
    policy.config.num_inference_steps = 4
    four = policy.predict_action_chunk(obs, noise=noise)
    cond = policy.ema_model.encode(policy.prepare_observation(obs))
    four_direct = policy.ema_model.chain(4).sample(policy.ema_model.u_fn(cond), noise)
    torch.testing.assert_close(four, four_direct, rtol=0, atol=0)
    assert (four - one).abs().max() > 1e-3
    policy.config.clip_sample_range = 0.05
    assert policy.predict_action_chunk(obs, noise=noise).abs().max() <= 0.05 + 1e-7
