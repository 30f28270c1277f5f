"""PPO fine-tuning loop: return goes up on a fast env, checkpoints round-trip, runs resume.

The fast tests use ``toy_reach`` (no simulator) and a small randomly initialised ``dmpo``
checkpoint; the integration test runs the real CLIs (``lerobot-train`` -> ``dmpo-finetune`` ->
``lerobot-eval``) on FetchReach.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from torchrl_ext.finetune import FinetuneConfig, main, run
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


def _save_tiny_checkpoint(path: Path) -> Path:
    policy, pre, post = tiny_dmpo_policy(4, 2, horizon=4, n_action_steps=2, seed=0)
    for obj in (policy, pre, post):
        obj.save_pretrained(path)
    return path


def _cfg(ckpt: Path, out: Path, **kw) -> FinetuneConfig:
    base = dict(
        checkpoint=str(ckpt), task="toy_reach", output_dir=str(out), seed=0, num_envs=8,
        env_steps_per_batch=1024, minibatch_size=128, num_epochs=5, actor_lr=3e-5, critic_lr=1e-3,
        exploration_sigma_min=0.1, exploration_sigma_max=1.0, reward_scale=0.1, bc_coeff=0.0,
        critic_warmup_iters=1, eval_every=0, eval_episodes=10, save_every=0, progress=False,
    )
    base.update(kw)
    return FinetuneConfig(**base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ft")
    ckpt = _save_tiny_checkpoint(tmp / "bc" / "pretrained_model")
    summary = run(_cfg(ckpt, tmp / "out", total_env_steps=20_480))
    return ckpt, tmp / "out", summary


def test_ppo_raises_return(trained):
    _, out, summary = trained
    before, after = summary["initial_eval"]["eval_return"], summary["final_eval"]["eval_return"]
    print(f"toy_reach deterministic eval return: before {before:.2f} -> after {after:.2f}")
    assert after > before + 5.0, (before, after)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "approx_kl" in r]
    assert len(train_rows) >= 20
    for key in ("approx_kl", "kl_approx", "clip_fraction", "explained_variance", "loss_critic", "fps",
                "train_return", "train_success", "bc_coeff", "epochs"):
        assert key in train_rows[-1], key
    assert not train_rows[0]["actor_trained"] and train_rows[1]["actor_trained"]  # critic warm-up
    for prev, r in itertools.pairwise(train_rows):  # an iteration's time = collection + update
        assert r["collect_s"] > 0 and r["update_s"] > 0
        steps = r["env_steps"] - prev["env_steps"]
        assert steps / r["fps"] == pytest.approx(r["collect_s"] + r["update_s"], rel=1e-6)
    assert (out / "curve.png").is_file() and (out / "summary.json").is_file()


def test_checkpoint_round_trips_through_lerobot_loader(trained):
    from lerobot.policies.factory import make_pre_post_processors

    bc, out, summary = trained
    path = Path(summary["checkpoint"])
    assert (out / "checkpoints" / "last" / "pretrained_model").resolve() == path.resolve()
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (path / name).is_file(), name
    policy = DMPOPolicy.from_pretrained(str(path))
    assert policy.config.type == "dmpo"
    assert policy.config.exploration_sigma_max == 1.0  # fine-tuning bounds recorded
    # the EMA copy (what LeRobot acts with) holds the fine-tuned weights, which moved from the BC ones
    for a, b in zip(policy.ema_model.state_dict().values(), policy.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    bc_weights = load_file(bc / "model.safetensors")
    ft_weights = load_file(path / "model.safetensors")
    key = next(k for k in ft_weights if k.startswith("model.velocity.out_proj.weight"))
    assert not torch.equal(bc_weights[key], ft_weights[key])
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    batch = pre({"observation.state": torch.tensor([[0.1, -0.2, 0.5, 0.3]])})
    policy.reset()
    action = post(policy.select_action(batch))
    assert action.shape == (1, 2) and torch.isfinite(action).all()


def test_metrics_log_both_scores_and_the_sampled_one_is_what_the_checkpoint_does(trained):
    """Every evaluation logs the deterministic (e = 0) score and the score of the policy as lerobot-eval
    runs it (e ~ N(0, I), no exploration noise); the latter's action is the saved checkpoint's own."""
    from tensordict import TensorDict

    from torchrl_ext.actors import DMPOActor

    _, out, summary = trained
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval_success" in r]
    assert len(evals) == 2  # eval_every=0: before and after
    for r in evals + [summary["initial_eval"], summary["final_eval"]]:
        for prefix in ("eval", "eval_sampled"):
            assert 0.0 <= r[f"{prefix}_success"] <= 1.0 and r[f"{prefix}_decisions"] >= 1
            assert isinstance(r[f"{prefix}_return"], float)
    path = summary["checkpoint"]
    actor = DMPOActor.from_pretrained(path)
    policy = DMPOPolicy.from_pretrained(path).eval()
    obs = torch.rand(5, 4) * 2 - 1  # normalised observations
    td = TensorDict({"observation.state": obs}, batch_size=[5])
    actor.sampled_noise_action(td, generator=torch.Generator().manual_seed(3))
    e = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(3))
    chunk = policy.predict_action_chunk({"observation.state": obs}, noise=e)
    torch.testing.assert_close(td["action"], chunk[:, :2], rtol=0, atol=1e-6)


def test_resume_continues_from_last_checkpoint(tmp_path, capsys):
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    out = tmp_path / "out"
    args = [f"--checkpoint={ckpt}", "--task=toy_reach", f"--output_dir={out}", "--num_envs=2",
            "--env_steps_per_batch=64", "--minibatch_size=16", "--num_epochs=1", "--eval_episodes=1",
            "--eval_every=0", "--save_every=1", "--progress=false", "--critic_warmup_iters=1",
            "--bc_schedule=linear", "--bc_coeff=0.2", "--bc_decay_iters=10"]
    assert main([*args, "--total_env_steps=128"]) == 0  # two iterations
    state = torch.load(out / "checkpoints" / "last" / "training_state.pt", weights_only=True)
    assert state["iteration"] == 2 and state["env_steps"] == 128
    capsys.readouterr()
    assert main([*args, "--total_env_steps=256"]) == 2  # a new run over an existing one: one line, rc 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dmpo-finetune: error:") and "--resume=true" in err[0]
    # an interrupted save leaves a partial temp folder: `last` still points at the complete one
    (out / "checkpoints" / ".tmp_000003").mkdir()
    (out / "checkpoints" / ".tmp_000003" / "partial").write_text("x")
    assert (out / "checkpoints" / "last").resolve().name == "000002"
    with open(out / "metrics.jsonl", "a") as f:  # iteration 3 was logged before the interruption
        f.write(json.dumps({"iteration": 3, "env_steps": 192, "approx_kl": 9.9}) + "\n")
    # saved options + override; `yes` is a boolean to draccus, so it must resume the saved run too
    assert main(["--resume=yes", f"--output_dir={out}", "--total_env_steps=256"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iteration"] == 4 and summary["env_steps"] == 256
    saved = json.loads((out / "finetune_config.json").read_text())
    assert saved["total_env_steps"] == 256 and saved["num_envs"] == 2  # the override was written back
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if "approx_kl" in r] == [1, 2, 3, 4]  # iteration 3 once, re-run
    assert all(r["approx_kl"] != 9.9 for r in rows if "approx_kl" in r)
    assert sum(1 for r in rows if r.get("final")) == 1
    state2 = torch.load(out / "checkpoints" / "last" / "training_state.pt", weights_only=True)
    # the frozen BC reference survives the resume; the BC schedule kept counting (3 actor iterations)
    bc = load_file(ckpt / "model.safetensors")
    ref = {k: v for k, v in state2["loss"].items() if k.startswith("reference_network.")}
    assert ref and all(torch.equal(v, bc["model." + k.removeprefix("reference_network.")]) for k, v in ref.items())
    assert int(state2["loss"]["bc_schedule_step"]) == 3
    assert float(state2["loss"]["bc_coeff"]) == pytest.approx(0.2 * (1 - 3 / 10))
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000001", "000002", "000003", "000004", "last"]
    # a later plain resume keeps the latest budget (nothing left to run), whatever the spelling
    assert main(["--resume", "on", f"--output_dir={out}"]) == 0
    assert json.loads((out / "summary.json").read_text())["iteration"] == 4


def test_resume_spellings_and_a_missing_saved_config(tmp_path, capsys):
    """Every boolean draccus accepts selects the saved options; `--resume=false` spelt any way does not."""
    from torchrl_ext.training.cli import _where

    for spelling in ("true", "True", "TRUE", "yes", "on"):
        where = _where(FinetuneConfig, [f"--resume={spelling}", f"--output_dir={tmp_path}"])
        assert where.resume is True and where.output_dir == str(tmp_path), spelling
    for spelling in ("false", "no", "off"):
        assert _where(FinetuneConfig, [f"--resume={spelling}"]).resume is False, spelling
    assert main(["--resume=1", f"--output_dir={tmp_path}"]) == 2  # draccus reads no bool in it: refused
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "resume" in err[0] and "bool" in err[0]
    assert main(["--resume=yes", f"--output_dir={tmp_path / 'none'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "finetune_config.json does not exist" in err[0]


def test_new_run_after_a_kill_before_the_first_checkpoint_keeps_no_stale_rows(tmp_path, capsys):
    """A run killed before its first checkpoint leaves metrics rows and maybe a half-written checkpoint;
    a new run in that folder removes them (and says so), so its metrics start at iteration 0."""
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    out = tmp_path / "out"
    (out / "checkpoints" / ".tmp_000004").mkdir(parents=True)
    (out / "metrics.jsonl").write_text("".join(json.dumps({"iteration": i, "env_steps": 64 * i}) + "\n"
                                               for i in range(4)))
    run(_cfg(ckpt, out, num_envs=2, env_steps_per_batch=64, minibatch_size=16, num_epochs=1, eval_episodes=1,
             total_env_steps=128))
    assert "stopped before its first checkpoint" in capsys.readouterr().err
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1, 2, 2] and rows[-1]["final"]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000002", "last"]


def test_a_tiny_budget_is_not_rounded_up_to_a_whole_batch(tmp_path):
    """--total_env_steps below one batch collects about that many steps, not env_steps_per_batch."""
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    summary = run(_cfg(ckpt, tmp_path / "out", num_envs=2, env_steps_per_batch=2048, minibatch_size=16,
                       num_epochs=1, eval_episodes=1, total_env_steps=128))
    assert 128 <= summary["env_steps"] < 512  # before: one batch of 2048 env steps


def test_resumed_run_repeats_the_uninterrupted_one(tmp_path):
    """Stopped after iteration 2 and resumed to 4, a run logs exactly the metrics of one that ran 4
    iterations at once and ends with the same weights (same seed, same options)."""
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    kw = dict(num_envs=2, env_steps_per_batch=64, minibatch_size=16, num_epochs=2, eval_episodes=2, save_every=2,
              bc_coeff=0.2)
    run(_cfg(ckpt, tmp_path / "once", total_env_steps=256, **kw))
    run(_cfg(ckpt, tmp_path / "twice", total_env_steps=128, **kw))
    run(_cfg(ckpt, tmp_path / "twice", total_env_steps=256, resume=True, **kw))

    def rows(name):
        return [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    once, twice = rows("once"), rows("twice")
    assert [r["iteration"] for r in once] == [r["iteration"] for r in twice] == [0, 1, 2, 3, 4, 4]
    for a, b in zip(once, twice, strict=True):
        timing = ("wall_s", "fps", "collect_s", "update_s")
        assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    assert "approx_kl" in once[3] and once[3]["actor_trained"]  # the compared rows include PPO updates
    wa, wb = (load_file(tmp_path / n / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
              for n in ("once", "twice"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("field", ["reward", "observation"])
def test_nan_from_the_env_stops_the_run_before_it_reaches_the_weights(tmp_path, monkeypatch, field):
    """A NaN reward or an inf observation in iteration 3 is refused naming the key (the reward by the
    batch check, the observation already by the actor); the checkpoint of iteration 2 (``last``) is
    intact and finite, and no later one was written."""
    from torchrl_ext.envs import ToyReachEnv
    from torchrl_ext.ppo import NonFiniteBatchError

    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    calls = {"n": 0}
    step = ToyReachEnv.step

    def faulty_step(self, action):
        obs, reward, term, trunc, info = step(self, action)
        calls["n"] += 1
        if calls["n"] == 60 + 2 * 64 + 5:  # after the initial evaluation (<= 60 steps), in the third batch
            if field == "reward":
                reward = float("nan")
            else:
                obs = {"agent_pos": obs["agent_pos"].copy()}
                obs["agent_pos"][1] = float("inf")
        return obs, reward, term, trunc, info

    monkeypatch.setattr(ToyReachEnv, "step", faulty_step)
    error, match = ((NonFiniteBatchError, r"iteration 3: .*NaN/inf values in \('next', 'reward'\)")
                    if field == "reward" else (ValueError, r"`observation.state` contains 1 NaN/inf values"))
    out = tmp_path / "out"
    with pytest.raises(error, match=match):
        run(_cfg(ckpt, out, num_envs=1, env_steps_per_batch=64, minibatch_size=16, num_epochs=1, eval_episodes=1,
                 save_every=1, total_env_steps=64 * 5))
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000001", "000002", "last"]
    weights = load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert all(torch.isfinite(v).all() for v in weights.values())
    state = torch.load(out / "checkpoints" / "last" / "training_state.pt", weights_only=True)
    assert state["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in state["loss"].values() if v.is_floating_point())


def _one_iteration_run(tmp_path: Path) -> tuple[Path, Path]:
    """A one-iteration fine-tuning run to resume from: ``(checkpoint, output_dir)``."""
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    out = tmp_path / "out"
    run(_cfg(ckpt, out, num_envs=2, env_steps_per_batch=64, minibatch_size=16, num_epochs=1, eval_episodes=1,
             total_env_steps=64))
    return ckpt, out


def test_resume_from_damaged_training_state_names_the_file(tmp_path):
    ckpt, out = _one_iteration_run(tmp_path)
    state_file = out / "checkpoints" / "last" / "training_state.pt"
    state_file.write_bytes(state_file.read_bytes()[:100])
    with pytest.raises(ValueError, match="cannot read .*training_state.pt.*damaged"):
        run(_cfg(ckpt, out, resume=True, total_env_steps=128))


class _Payload:
    """Pickles to a call of ``_record_call``: loading it with weights_only=False would run code."""

    def __reduce__(self):
        return (_record_call, ("payload ran",))


_CALLS: list[str] = []


def _record_call(msg: str) -> str:
    _CALLS.append(msg)
    return msg


def test_training_state_with_a_pickle_payload_is_refused(tmp_path):
    ckpt, out = _one_iteration_run(tmp_path)
    state_file = out / "checkpoints" / "last" / "training_state.pt"
    state = torch.load(state_file, weights_only=True)  # what the package writes loads safely
    state["history"]["note"] = _Payload()
    torch.save(state, state_file)
    with pytest.raises(ValueError, match=r"training_state.pt holds objects other than tensors.*refused"):
        run(_cfg(ckpt, out, resume=True, total_env_steps=128))
    assert _CALLS == []  # the payload never ran


def test_resume_without_checkpoint_and_missing_checkpoint_fail(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        run(FinetuneConfig(task="toy_reach", output_dir=str(tmp_path / "o"), resume=True))
    with pytest.raises(ValueError, match="--checkpoint is required"):
        run(FinetuneConfig(task="toy_reach", output_dir=str(tmp_path / "o")))
    ckpt = _save_tiny_checkpoint(tmp_path / "bc" / "pretrained_model")
    with pytest.raises(ValueError, match="--task is required: one of .*PickCube-v1"):
        run(FinetuneConfig(checkpoint=str(ckpt), output_dir=str(tmp_path / "o")))


@pytest.mark.integration
@pytest.mark.slow
def test_cli_pipeline_lerobot_train_finetune_eval(tmp_path):
    """lerobot-train (BC) -> dmpo-finetune (PPO, FetchReach) -> lerobot-eval on the fine-tuned checkpoint."""
    from conftest import run_cli

    from lerobot_dmpo.envs.record import record_dataset

    record_dataset("FetchReach-v4", tmp_path / "reach", 3, seed=0, progress=False)
    run_cli([
        "lerobot-train", "--policy.type=dmpo", "--policy.hidden_dim=64", "--policy.num_blocks=1",
        "--policy.state_embed_dim=32", "--policy.time_embed_dim=16", "--policy.scheduler_warmup_steps=5",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/reach",
        f"--dataset.root={tmp_path / 'reach'}", f"--output_dir={tmp_path / 'bc'}", "--steps=20", "--batch_size=16",
        "--save_freq=20", "--env_eval_freq=0", "--num_workers=0", "--trackio.enable=false", "--seed=0",
    ], timeout=600)
    bc = tmp_path / "bc" / "checkpoints" / "last" / "pretrained_model"
    run_cli([
        "dmpo-finetune", f"--checkpoint={bc}", "--task=FetchReach-v4", f"--output_dir={tmp_path / 'ppo'}",
        "--num_envs=2", "--env_steps_per_batch=64", "--minibatch_size=16", "--num_epochs=1",
        "--total_env_steps=128", "--eval_episodes=1", "--progress=false",
    ], timeout=600)
    ft = tmp_path / "ppo" / "checkpoints" / "last" / "pretrained_model"
    assert DMPOPolicy.from_pretrained(str(ft)).config.type == "dmpo"
    run_cli([
        "lerobot-eval", f"--policy.path={ft}", "--env.type=gymnasium_robotics", "--env.task=FetchReach-v4",
        "--eval.n_episodes=2", "--eval.batch_size=1", "--policy.device=cpu",
        f"--output_dir={tmp_path / 'eval'}", "--seed=0",
    ], timeout=600)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
