"""Each generator samples with its own number of steps and sampler unless told otherwise.

``num_inference_steps`` left unset resolves to the generator's default (MeanFlow 1, flow matching and
diffusion 10), an explicit value is kept, the saved ``config.json`` holds the resolved integer, and a
checkpoint written before the per-generator defaults (an explicit 1 in its ``config.json``) keeps 1.
Steps are counted as calls of the network the policy acts with, not read off the config.
"""

import json

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DEFAULT_INFERENCE_STEPS, DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOPolicy

STATE = {"observation.state": PolicyFeature(FeatureType.STATE, (5,))}
ACT = {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def _policy(**kw) -> DMPOPolicy:
    torch.manual_seed(0)
    cfg = DMPOConfig(input_features=dict(STATE), output_features=dict(ACT), device="cpu", hidden_dim=32,
                     num_blocks=1, state_embed_dim=16, time_embed_dim=16, **kw)
    return DMPOPolicy(cfg).eval()


def network_calls(policy: DMPOPolicy, batch: int = 3) -> int:
    """Calls of the acting network (the EMA copy) while ``predict_action_chunk`` makes one chunk."""
    calls = []
    handle = policy.inference_model.velocity.register_forward_hook(lambda *_: calls.append(1))
    try:
        obs = {"observation.state": torch.rand(batch, 5, generator=torch.Generator().manual_seed(1)) * 2 - 1}
        chunk = policy.predict_action_chunk(obs)
    finally:
        handle.remove()
    assert chunk.shape == (batch, policy.config.horizon, 2) and torch.isfinite(chunk).all()
    return len(calls)


@pytest.mark.parametrize("generator, steps", [("meanflow", 1), ("flow_matching", 10), ("diffusion", 10)])
def test_each_generator_defaults_to_its_own_steps(generator, steps):
    assert DEFAULT_INFERENCE_STEPS[generator] == steps
    cfg = DMPOConfig(generator=generator)
    assert cfg.num_inference_steps == steps and type(cfg.num_inference_steps) is int
    assert network_calls(_policy(generator=generator)) == steps


def test_diffusion_samples_with_ddpm_by_default_and_an_explicit_ddim_is_kept():
    """The default sampler (DDPM, measured against DDIM ``eta = 0`` / 1 on a real checkpoint, see the
    config docstring) draws fresh noise at each step; deterministic DDIM maps one ``e`` to one chunk."""
    assert DMPOConfig(generator="diffusion").diffusion_sampler == "ddpm"
    obs = {"observation.state": torch.rand(4, 5, generator=torch.Generator().manual_seed(3)) * 2 - 1}
    noise = torch.randn(4, 9, 2, generator=torch.Generator().manual_seed(4))
    chunks = {}
    for name, kw in {"default": {}, "ddim": {"diffusion_sampler": "ddim"},
                     "ddim_eta1": {"diffusion_sampler": "ddim", "ddim_eta": 1.0}}.items():
        policy = _policy(generator="diffusion", **kw)
        with torch.no_grad():  # a non-trivial network: the zero-initialised FiLM output would hide the input
            for p in policy.inference_model.velocity.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(5)))
        torch.manual_seed(6)
        chunks[name] = (policy.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(obs, noise=noise))
    a, b = chunks["ddim"]
    assert torch.equal(a, b)  # eta = 0: deterministic given e
    for name in ("default", "ddim_eta1"):
        a, b = chunks[name]
        assert (a - b).abs().mean() > 1e-3, name  # the per-step noise changes the chunk for the same e
    assert DMPOConfig(generator="diffusion", diffusion_sampler="ddim").diffusion_sampler == "ddim"


@pytest.mark.parametrize("generator, steps", [("meanflow", 4), ("flow_matching", 1), ("diffusion", 1),
                                              ("diffusion", 25)])
def test_an_explicit_num_inference_steps_is_kept(generator, steps):
    assert DMPOConfig(generator=generator, num_inference_steps=steps).num_inference_steps == steps
    assert network_calls(_policy(generator=generator, num_inference_steps=steps)) == steps


def test_a_short_forward_process_defaults_to_all_its_steps_and_bad_values_name_the_field():
    assert DMPOConfig(generator="diffusion", diffusion_train_steps=4).num_inference_steps == 4
    assert DMPOConfig(generator="diffusion", diffusion_train_steps=20).num_inference_steps == 10
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="num_inference_steps"):
            DMPOConfig(generator="diffusion", num_inference_steps=bad)
    with pytest.raises(ValueError, match=r"num_inference_steps.*num_train_steps=4"):
        DMPOConfig(generator="diffusion", diffusion_train_steps=4, num_inference_steps=5)
    # frozen_chain_steps is checked against the resolved default: 9 of 10 is fine, 10 of 10 is not
    assert DMPOConfig(generator="diffusion", frozen_chain_steps=9).frozen_chain_steps == 9
    with pytest.raises(ValueError, match=r"frozen_chain_steps.*num_inference_steps=10"):
        DMPOConfig(generator="diffusion", frozen_chain_steps=10)
    with pytest.raises(ValueError, match=r"frozen_chain_steps.*num_inference_steps=1"):
        DMPOConfig(frozen_chain_steps=1)


@pytest.mark.parametrize("generator", ["flow_matching", "diffusion"])
def test_a_saved_checkpoint_holds_the_resolved_steps_and_round_trips_them(generator, tmp_path):
    policy = _policy(generator=generator)
    policy.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["generator"] == generator and saved["num_inference_steps"] == 10  # an int, not null
    again = DMPOPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert again.config.num_inference_steps == 10 and network_calls(again) == 10
    # an explicit value survives the round trip too
    explicit = _policy(generator=generator, num_inference_steps=3)
    explicit.save_pretrained(tmp_path / "k3")
    assert json.loads((tmp_path / "k3" / "config.json").read_text())["num_inference_steps"] == 3
    assert network_calls(DMPOPolicy.from_pretrained(tmp_path / "k3").eval()) == 3


def test_a_diffusion_checkpoint_saved_before_the_per_generator_defaults_keeps_its_one_step(tmp_path):
    """Before this change every checkpoint's config.json held ``num_inference_steps: 1`` (the MeanFlow
    default) and the DDIM ``eta = 0`` sampler; such a checkpoint loads and acts exactly as saved."""
    from lerobot.configs.policies import PreTrainedConfig

    policy = _policy(generator="diffusion")
    policy.save_pretrained(tmp_path / "old")
    path = tmp_path / "old" / "config.json"
    old = json.loads(path.read_text())
    old.update(num_inference_steps=1, diffusion_sampler="ddim", ddim_eta=0.0)  # what the old code wrote
    path.write_text(json.dumps(old, indent=4))
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "old")  # the way lerobot-eval reads it
    assert isinstance(cfg, DMPOConfig) and cfg.num_inference_steps == 1
    assert (cfg.diffusion_sampler, cfg.ddim_eta) == ("ddim", 0.0)
    loaded = DMPOPolicy.from_pretrained(tmp_path / "old").eval()
    assert loaded.config.num_inference_steps == 1 and network_calls(loaded) == 1
    # deterministic one DDIM step: the same noise gives the same chunk, as the old code acted
    noise = torch.randn(2, loaded.config.horizon, 2, generator=torch.Generator().manual_seed(2))
    obs = {"observation.state": torch.zeros(2, 5)}
    assert torch.equal(loaded.predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise))
    # and a lerobot-eval style override still wins over the saved value
    over = PreTrainedConfig.from_pretrained(tmp_path / "old", cli_overrides=["--num_inference_steps=10"])
    assert over.num_inference_steps == 10
