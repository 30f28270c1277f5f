"""The ``dmpo`` LeRobot policy in-process: config validation, bad input, shapes, hooks, save/load."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from lerobot_dmpo.nn.encoders import random_shift

STATE = {"observation.state": PolicyFeature(FeatureType.STATE, (6,))}
CAM = {"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))}
ACT = {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def _cfg(inputs=None, **kw):
    kw.setdefault("hidden_dim", 32)
    kw.setdefault("num_blocks", 2)
    return DMPOConfig(input_features=dict(inputs or STATE), output_features=dict(ACT), device="cpu", **kw)


def _batch(cfg, b=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {"action": torch.rand(b, cfg.horizon, 2, generator=g) * 2 - 1}
    for k, ft in cfg.input_features.items():
        out[k] = torch.rand(b, cfg.n_obs_steps, *ft.shape, generator=g)
    return out


@pytest.mark.parametrize(
    "field, value",
    [("dispersive_variant", "triplet"), ("dispersive_layer", "penultimate"), ("time_sampler", "beta"),
     ("target_method", "autograd"), ("generator", "ddpm"), ("n_action_steps", 20), ("horizon", 0),
     ("flow_ratio", 2.0), ("exploration_sigma_min", 1.0), ("ema_decay", 1.0), ("state_noise_std", -0.1),
     ("temporal_ensemble_coeff", 0.01), ("temporal_ensemble_coeff", float("nan"))],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        _cfg(**{field: value})


def test_missing_action_feature_is_named():
    cfg = DMPOConfig(input_features=dict(STATE), output_features={}, device="cpu")
    with pytest.raises(ValueError, match="action"):
        DMPOPolicy(cfg)


def test_no_usable_input_is_named():
    cfg = DMPOConfig(input_features={}, output_features=dict(ACT), device="cpu")
    with pytest.raises(ValueError, match="observation.state"):
        DMPOPolicy(cfg)


def test_image_smaller_than_a_vit_patch_is_named():
    cfg = _cfg({**STATE, "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 6, 32))})
    with pytest.raises(ValueError, match="vit_patch_size"):
        DMPOPolicy(cfg)


@pytest.mark.parametrize("key", ["observation.state", "action"])
def test_nan_in_batch_names_the_key(key):
    policy = DMPOPolicy(_cfg())
    batch = _batch(policy.config)
    batch[key][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=key):
        policy(batch)


def test_missing_input_and_wrong_action_shape_are_named():
    policy = DMPOPolicy(_cfg())
    batch = _batch(policy.config)
    with pytest.raises(ValueError, match=rf"action.*horizon={policy.config.horizon}"):
        policy({**batch, "action": batch["action"][:, :3]})
    with pytest.raises(KeyError, match="observation.state"):
        policy({"action": batch["action"]})
    policy.eval()
    with pytest.raises(ValueError, match="observation.state"):
        policy.select_action({"observation.state": torch.full((1, 6), float("inf"))})


@pytest.mark.parametrize("inputs", [STATE, {**STATE, **CAM}], ids=["state", "state+camera"])
@pytest.mark.parametrize("layer", ["obs_embedding", "early", "all"])
def test_forward_backward_and_logged_losses(inputs, layer):
    policy = DMPOPolicy(_cfg(inputs, dispersive_variant="infonce_l2", dispersive_layer=layer))
    loss, logs = policy(_batch(policy.config))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert {"meanflow_loss", "dispersive_loss", "fm_loss"} <= set(logs)
    # InfoNCE-L2 of a batch is a log-mean-exp of -distances: negative and non-zero for distinct features
    assert logs["dispersive_loss"] < 0
    assert loss.item() == pytest.approx(logs["meanflow_loss"] + 0.5 * logs["dispersive_loss"], rel=1e-4)
    assert all(isinstance(v, float) for v in logs.values())
    loss.backward()
    grads = [p.grad for p in policy.model.velocity.parameters()]
    assert all(g is not None for g in grads)
    assert policy.model.exploration_std.net[0].weight.grad is None  # RL-only head untouched by BC
    per_sample, _ = policy(_batch(policy.config), reduction="none")
    assert per_sample.shape == (8,)


@pytest.mark.parametrize("layer", ["obs_embedding", "mid"])
def test_bc_loss_with_jvp_and_finite_difference_targets_agree_float64(layer):
    """The BC step's two targets (the network's tangent pass and the central difference, each only on
    the rows with r != t) give the same loss and gradients, the dispersive loss hooked on a block too."""
    out = {}
    for method in ("jvp", "finite_difference"):
        torch.manual_seed(0)
        policy = DMPOPolicy(_cfg(dispersive_variant="infonce_l2", dispersive_layer=layer, target_method=method,
                                 fd_eps=1e-6)).double()
        for p in policy.model.velocity.parameters():  # FiLM starts at zero: randomise every path
            p.data.normal_(0, 0.2)
        batch = {k: v.double() for k, v in _batch(policy.config, b=16).items()}
        torch.manual_seed(1)
        loss, logs = policy(batch)
        loss.backward()
        out[method] = loss.detach(), logs, [p.grad for p in policy.model.parameters() if p.grad is not None]
    (l_j, logs_j, g_j), (l_f, logs_f, g_f) = out["jvp"], out["finite_difference"]
    assert len(g_j) == len(g_f) > 10 and logs_j["dispersive_loss"] == logs_f["dispersive_loss"]
    assert abs(l_j - l_f) <= 1e-6 and max((a - b).abs().max().item() for a, b in zip(g_j, g_f, strict=True)) <= 1e-6
    assert logs_j["meanflow_loss"] > 1e-1 and logs_j["meanflow_mse"] != logs_j["fm_loss"]


def test_dispersive_hooks_are_free_at_inference():
    policy = DMPOPolicy(_cfg(dispersive_variant="infonce_l2", dispersive_layer="all")).eval()
    blocks = policy.inference_model.velocity.blocks
    policy.select_action({"observation.state": torch.rand(2, 6)})
    assert all(len(b._forward_hooks) == 0 for b in blocks)


def test_dispersive_weight_zero_equals_variant_none():
    torch.manual_seed(0)
    p1 = DMPOPolicy(_cfg(dispersive_variant="infonce_l2", dispersive_weight=0.0))
    p2 = DMPOPolicy(_cfg(dispersive_variant="none"))
    p2.load_state_dict(p1.state_dict())
    batch = _batch(p1.config)
    torch.manual_seed(1)
    l1, _ = p1(batch)
    torch.manual_seed(1)
    l2, _ = p2(batch)
    torch.testing.assert_close(l1, l2)


def test_select_action_receding_horizon_and_chunk_shapes():
    policy = DMPOPolicy(_cfg(horizon=8, n_action_steps=4)).eval()
    obs = {"observation.state": torch.rand(3, 6)}
    chunk = policy.predict_action_chunk(obs, noise=torch.zeros(3, 8, 2))
    assert chunk.shape == (3, 8, 2) and chunk.abs().max() <= 1.0
    policy.reset()
    acts = [policy.select_action(obs, noise=torch.zeros(3, 8, 2)) for _ in range(4)]
    assert len(policy._queues["action"]) == 0
    start = policy.config.n_obs_steps - 1  # the chunk's first row is the newest history frame's action
    torch.testing.assert_close(torch.stack(acts, 1), chunk[:, start : start + 4])


def test_ema_update_moves_towards_weights_and_sync():
    policy = DMPOPolicy(_cfg(ema_decay=0.9, ema_warmup=1))
    w = policy.model.velocity.out_proj.weight
    with torch.no_grad():
        w.add_(1.0)
    before = policy.ema_model.velocity.out_proj.weight.clone()
    policy.update()  # decay = min(0.9, 1 / 1) = 0.9
    torch.testing.assert_close(policy.ema_model.velocity.out_proj.weight, 0.9 * before + 0.1 * w.detach())
    policy.sync_ema_from_model()
    torch.testing.assert_close(policy.ema_model.velocity.out_proj.weight, w.detach(), rtol=0, atol=0)


@pytest.mark.parametrize("std", [0.0, 0.2])
def test_state_noise_is_added_to_states_in_training_only(std):
    torch.manual_seed(0)
    cfg = _cfg({**STATE, **CAM}, state_noise_std=std)
    policy = DMPOPolicy(cfg)
    batch = _batch(cfg, b=256)
    before = {k: v.clone() for k, v in batch.items()}
    seen = []
    real = policy.model.compute_loss
    policy.model.compute_loss = lambda b: (seen.append(b), real(b))[1]
    policy.train()
    policy(batch)
    policy.eval()
    policy(batch)
    assert all(torch.equal(batch[k], before[k]) for k in batch)  # the caller's batch is untouched
    (train_in, eval_in) = seen
    diff = train_in["observation.state"] - batch["observation.state"]
    assert diff.std().item() == pytest.approx(std, abs=0.01) and abs(diff.mean().item()) < 0.01
    assert torch.equal(train_in["observation.images.top"], batch["observation.images.top"])  # images: no noise
    assert torch.equal(eval_in["observation.state"], batch["observation.state"])  # evaluation: no noise


@pytest.mark.parametrize("hold", [False, True])
def test_hold_noise_reuses_one_draw_per_episode(hold):
    torch.manual_seed(0)
    policy = DMPOPolicy(_cfg(n_action_steps=1, hold_noise=hold)).eval()  # re-plans at every call
    obs = {"observation.state": torch.rand(3, 6, generator=torch.Generator().manual_seed(1))}
    before = obs["observation.state"].clone()
    first = [policy.select_action(obs) for _ in range(3)]  # the same observation every step
    policy.reset()
    second = policy.select_action(obs)
    assert torch.equal(obs["observation.state"], before)
    same = [torch.equal(first[0], a) for a in first[1:]]
    assert same == [hold, hold]  # held: one e per episode, so the same chunk; else a fresh e per chunk
    assert not torch.equal(first[0], second)  # a new episode draws a new e
    policy.reset()  # an episode with another number of envs gets a draw of its size
    assert policy.select_action({"observation.state": obs["observation.state"][:2]}).shape == (2, 2)


def test_temporal_ensemble_averages_every_chunk_predicted_for_the_step():
    torch.manual_seed(0)
    coeff = 0.5
    policy = DMPOPolicy(_cfg(n_action_steps=1, temporal_ensemble_coeff=coeff)).eval()
    obs = {"observation.state": torch.rand(3, 6, generator=torch.Generator().manual_seed(1))}
    g = torch.Generator().manual_seed(2)
    noises = [torch.randn(3, policy.config.horizon, 2, generator=g) for _ in range(3)]
    start = policy.config.n_obs_steps - 1
    chunks = [policy.predict_action_chunk(obs, noise=e)[:, start:] for e in noises]  # what each step plans
    acts = [policy.select_action(obs, noise=e) for e in noises]
    w = torch.exp(-coeff * torch.arange(3.0))  # w[0]: the oldest chunk
    for step in range(3):
        expected = sum(w[i] * chunks[i][:, step - i] for i in range(step + 1)) / w[: step + 1].sum()
        torch.testing.assert_close(acts[step], expected)
    assert not torch.allclose(acts[1], chunks[1][:, 0])  # an ensemble, not the newest chunk alone
    policy.reset()  # a new episode starts from its first chunk alone
    torch.testing.assert_close(policy.select_action(obs, noise=noises[2]), chunks[2][:, 0])


def test_random_shift_is_a_translation():
    img = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).reshape(2, 3, 8, 8)
    out = random_shift(img, pad=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == img.shape
    assert torch.equal(random_shift(img, pad=0), img)
    # each output is a crop of the replicate-padded input: some window of it must match exactly
    padded = torch.nn.functional.pad(img, (2, 2, 2, 2), mode="replicate")
    for i in range(2):
        assert any(torch.equal(out[i], padded[i, :, y:y + 8, x:x + 8]) for y in range(5) for x in range(5))


def test_save_load_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    policy = DMPOPolicy(_cfg({**STATE, **CAM}))
    policy.update()
    policy.save_pretrained(tmp_path)
    loaded = DMPOPolicy.from_pretrained(tmp_path)
    sd1, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd1.keys() == sd2.keys()
    for k in sd1:
        assert torch.equal(sd1[k], sd2[k]), k
    obs = {"observation.state": torch.rand(2, 6), "observation.images.top": torch.rand(2, 3, 32, 32)}
    noise = torch.randn(2, policy.config.horizon, 2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        policy.eval().predict_action_chunk(obs, noise=noise), loaded.eval().predict_action_chunk(obs, noise=noise),
        rtol=0, atol=0,
    )


def test_corrupted_checkpoint_raises(tmp_path):
    policy = DMPOPolicy(_cfg())
    policy.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match="model.safetensors is not a readable safetensors file.*corrupted"):
        DMPOPolicy.from_pretrained(tmp_path)


def _saved_tiny(path):
    from torchrl_ext.testing import tiny_dmpo_policy

    policy, pre, post = tiny_dmpo_policy(4, 2)
    for obj in (policy, pre, post):
        obj.save_pretrained(path)
    return path


@pytest.mark.parametrize("damage", ["truncated_json", "no_normalizer", "truncated_stats", "nan_stats", "nan_weights"])
def test_damaged_processor_files_and_weights_are_refused_naming_the_file(tmp_path, damage):
    """The processors beside the weights are checked before anything loads: an error naming the file,
    never a policy that runs unnormalised or with NaN statistics."""
    import json

    from safetensors.torch import load_file, save_file

    path = _saved_tiny(tmp_path / "ckpt")
    pre = path / "policy_preprocessor.json"
    stats = next(path.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    if damage == "truncated_json":
        pre.write_text(pre.read_text()[:200])
        match = "policy_preprocessor.json is not valid JSON"
    elif damage == "no_normalizer":
        spec = json.loads(pre.read_text())
        spec["steps"] = [st for st in spec["steps"] if st["registry_name"] != "normalizer_processor"]
        pre.write_text(json.dumps(spec))
        match = "policy_preprocessor.json has no 'normalizer_processor' step"
    elif damage == "truncated_stats":
        stats.write_bytes(stats.read_bytes()[:50])
        match = f"{stats.name} is not a readable safetensors file"
    elif damage == "nan_stats":
        t = load_file(stats)
        t[sorted(t)[0]] = torch.full_like(t[sorted(t)[0]], float("nan"))
        save_file(t, stats)
        match = f"{stats.name} holds NaN/inf"
    else:
        w = load_file(path / "model.safetensors")
        key = sorted(k for k in w if k.startswith("model."))[0]
        w[key] = torch.full_like(w[key], float("inf"))
        save_file(w, path / "model.safetensors")
        match = r"model.safetensors holds NaN/inf weights"
    with pytest.raises(ValueError, match=match):
        DMPOPolicy.from_pretrained(path)


def test_dataset_stats_without_a_normalised_feature_are_refused():
    from lerobot_dmpo.processor_dmpo import make_dmpo_pre_post_processors

    cfg = _cfg()
    stats = {"observation.state": {"min": torch.zeros(6), "max": torch.ones(6)}}
    with pytest.raises(ValueError, match=r"meta/stats.json\) have no \['min', 'max'\] for `action`"):
        make_dmpo_pre_post_processors(cfg, stats)
    stats["action"] = {"min": torch.zeros(2), "max": torch.tensor([1.0, float("nan")])}
    with pytest.raises(ValueError, match=r"for `action` hold NaN/inf in 'max'"):
        make_dmpo_pre_post_processors(cfg, stats)
    stats["action"]["max"] = torch.ones(2)
    pre, post = make_dmpo_pre_post_processors(cfg, stats)  # complete statistics build the pipelines
    assert len(pre.steps) == 5 and len(post.steps) == 2


def test_checkpoint_with_missing_or_misshaped_weights_raises(tmp_path):
    from safetensors.torch import load_file, save_file

    policy = DMPOPolicy(_cfg())
    policy.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    tensors = load_file(weights)
    dropped = sorted(k for k in tensors if k.startswith("model."))[0]
    save_file({k: v for k, v in tensors.items() if k != dropped}, weights)
    with pytest.raises(ValueError, match=f"(?s)do not fit its dmpo config.*Missing key.*{dropped.replace('.', '[.]')}"):
        DMPOPolicy.from_pretrained(tmp_path)  # LeRobot alone would only log the missing key
    tensors[dropped] = torch.zeros(*tensors[dropped].shape, 3)
    save_file(tensors, weights)
    with pytest.raises(ValueError, match="(?s)do not fit its dmpo config.*size mismatch"):
        DMPOPolicy.from_pretrained(tmp_path)


def test_one_frame_for_a_history_policy_is_the_start_of_an_episode_when_acting_and_refused_in_training():
    torch.manual_seed(0)
    policy = DMPOPolicy(_cfg(n_obs_steps=2, horizon=9)).eval()
    frame = torch.rand(3, 6, generator=torch.Generator().manual_seed(1))
    noise = torch.randn(3, 9, 2, generator=torch.Generator().manual_seed(2))
    one = policy.predict_action_chunk({"observation.state": frame}, noise=noise)
    repeated = policy.predict_action_chunk({"observation.state": frame[:, None].repeat(1, 2, 1)}, noise=noise)
    torch.testing.assert_close(one, repeated, rtol=0, atol=0)
    other = policy.predict_action_chunk({"observation.state": torch.stack([frame.flip(0), frame], 1)}, noise=noise)
    assert (other - one).abs().max() > 1e-4  # the older frame is read, not dropped
    with pytest.raises(ValueError, match=r"observation.state.*3 observation frames.*n_obs_steps=2"):
        policy.predict_action_chunk({"observation.state": frame[:, None].repeat(1, 3, 1)})
    with pytest.raises(ValueError, match=r"noise.*\(3, 9, 2\)"):
        policy.predict_action_chunk({"observation.state": frame}, noise=noise[:, :8])
    policy.train()
    with pytest.raises(ValueError, match=r"observation.state.*no observation-history axis.*n_obs_steps=2"):
        policy({"observation.state": frame, "action": torch.zeros(3, 9, 2)})
