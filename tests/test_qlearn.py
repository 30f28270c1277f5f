"""MeanFlow Q-learning as a product: critics inside the ``dmpo`` checkpoint and best-of-K acting in the
LeRobot policy, the dataset -> transition conversion, and ``dmpo-qlearn`` offline -> online -> resume for
both algorithms (``mfq`` and TorchRL's ``FQLLoss``) on a real recorded LeRobotDataset and a real simulator.
The ``lerobot-eval`` round trip of a ``dmpo-qlearn`` checkpoint is in ``tests/test_lerobot_eval.py``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from tensordict import TensorDict

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.envs.record import record_dataset
from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from lerobot_dmpo.nn.critic import pick_best
from torchrl_ext.actors import DMPOActor
from torchrl_ext.objectives import MeanFlowQLoss, export_critics, import_critics, make_dmpo_qvalue
from torchrl_ext.qlearn import QLearnConfig, load_transitions, run
from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)
S, A, H, N = 4, 2, 4, 2
TASK = "FetchPickAndPlace-v4"


def _policy_with_critics(k: int = 3, n_obs: int = 1) -> DMPOPolicy:
    policy, _, _ = tiny_dmpo_policy(S, A, horizon=H, n_action_steps=N, n_obs_steps=n_obs, seed=0)
    policy.attach_critics(2, [16])
    policy.config.num_action_candidates = k
    torch.manual_seed(1)
    for p in policy.critic.parameters():  # non-trivial critics
        p.data.normal_(0, 0.5)
    return policy.eval()


def test_best_of_k_policy_executes_the_chunk_the_critics_value_most():
    policy = _policy_with_critics(k=3, n_obs=2)
    b = 5
    obs = {"observation.state": torch.randn(b, 2, S, generator=torch.Generator().manual_seed(0))}
    noise = torch.randn(3, b, H, A, generator=torch.Generator().manual_seed(2))
    chosen = policy.predict_action_chunk(obs, noise=noise)
    # by hand: every candidate's chunk, its executed rows (from n_obs_steps - 1), the mean of the two critics
    with torch.no_grad():
        cands = torch.stack([policy.inference_model.generate_actions(obs, noise=noise[j]) for j in range(3)])
        rows = cands[:, :, 1:1 + N]
        flat = obs["observation.state"].reshape(b, -1)
        q = torch.stack([torch.stack([net.mlp(torch.cat([flat, rows[j].reshape(b, -1)], -1)).squeeze(-1)
                                      for net in policy.critic.nets]).mean(0) for j in range(3)])
    best = q.argmax(0)
    assert len(set(best.tolist())) > 1  # the case is not trivial: different candidates win
    torch.testing.assert_close(chosen, cands[best, torch.arange(b)])
    # K = 1 with the same critics is the plain one-step sample
    policy.config.num_action_candidates = 1
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise[0]), cands[0])
    with pytest.raises(ValueError, match="num_action_candidates=3"):
        policy.config.num_action_candidates = 3
        policy.predict_action_chunk(obs, noise=noise[0])


def test_pick_best_selects_per_column_and_refuses_candidates_of_another_shape():
    values = torch.tensor([[0.1, 2.0, -1.0], [0.5, 1.0, -3.0]])  # (K=2, B=3): winners 1, 0, 0
    cands = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    best_value, best_cand = pick_best(values, cands)
    torch.testing.assert_close(best_value, torch.tensor([0.5, 2.0, -1.0]))
    torch.testing.assert_close(best_cand, torch.stack([cands[1, 0], cands[0, 1], cands[0, 2]]))
    with pytest.raises(ValueError, match=r"\(K, B\) = \(2, 3\)"):
        pick_best(values, cands[:, :2])
    with pytest.raises(ValueError, match="shape \\(K, B\\)"):
        pick_best(values[0], cands)


def test_best_of_k_needs_critics_and_critics_need_state_inputs():
    with pytest.raises(ValueError, match="num_action_candidates.*num_critics"):
        DMPOConfig(num_action_candidates=5)
    with pytest.raises(ValueError, match="num_critics"):
        DMPOConfig(num_critics=-1)
    with pytest.raises(ValueError, match="critic_hidden_dims"):
        DMPOConfig(critic_hidden_dims=[])


def test_checkpoint_with_critics_round_trips_exactly(tmp_path):
    policy = _policy_with_critics(k=4)
    policy.save_pretrained(tmp_path / "ckpt")
    cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert cfg["num_critics"] == 2 and cfg["critic_hidden_dims"] == [16] and cfg["num_action_candidates"] == 4
    loaded = DMPOPolicy.from_pretrained(tmp_path / "ckpt").eval()
    for a, b in zip(policy.critic.state_dict().values(), loaded.critic.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    obs = {"observation.state": torch.randn(3, S)}
    noise = torch.randn(4, 3, H, A)
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise))


def test_export_then_import_critics_moves_the_exact_weights():
    policy, pre, post = tiny_dmpo_policy(S, A, horizon=H, n_action_steps=N, seed=0)
    actor = DMPOActor(policy, preprocessor=pre, postprocessor=post)
    loss = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(16, 16)), num_qvalue_nets=3, num_candidates=4)
    td = TensorDict({"observation.state": torch.randn(6, S), "action": torch.rand(6, N, A) * 2 - 1}, [6])
    in_loss = loss._q(td, td["action"], loss.qvalue_network_params)  # (3, 6)
    assert policy.critic is None
    export_critics(loss)
    assert policy.config.num_critics == 3 and policy.config.num_action_candidates == 4
    with torch.no_grad():
        in_policy = policy.critic_values(policy.prepare_observation({"observation.state": td["observation.state"]}),
                                         td["action"])
    torch.testing.assert_close(in_policy, in_loss)  # the loss evaluates its ensemble vmapped: float rounding only
    for j, net in enumerate(policy.critic.nets):
        assert torch.equal(net.mlp[0].weight, loss.qvalue_network_params["module", "mlp", "0", "weight"][j])
    # a fresh loss on the same actor starts from the exported critics (and their targets)
    fresh = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(16, 16)), num_qvalue_nets=3)
    assert not torch.equal(fresh._q(td, td["action"], fresh.qvalue_network_params), in_loss)
    assert import_critics(fresh)
    assert torch.equal(fresh._q(td, td["action"], fresh.qvalue_network_params), in_loss)
    assert torch.equal(fresh._q(td, td["action"], fresh.target_qvalue_network_params), in_loss)
    other = MeanFlowQLoss(actor, make_dmpo_qvalue(actor, hidden_sizes=(8,)), num_qvalue_nets=3)
    assert not import_critics(other)  # another architecture: left as initialised


# ----------------------------------------------------------------------------- real data and simulator
@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """6 recorded episodes (expert, noisy and random players, sparse reward, a 30-step limit so that the
    random ones end truncated) and a small dmpo checkpoint with the dataset's normalisation."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp = tmp_path_factory.mktemp("qlearn")
    data = tmp / "mixed"
    record_dataset(TASK, data, 6, seed=0, quality_mix="expert=0.5,random=0.5", reward="sparse",
                   max_episode_steps=30, progress=False)
    stats = LeRobotDataset(f"local/{data.name}", root=data).meta.stats
    lo, hi = (torch.as_tensor(stats["observation.state"][k]).float() for k in ("min", "max"))
    policy, pre, post = tiny_dmpo_policy(
        lo.numel(), 4, horizon=H, n_action_steps=N, n_obs_steps=2, seed=0,
        state_low=lo, state_high=hi,
        action_low=torch.as_tensor(stats["action"]["min"]).float(),
        action_high=torch.as_tensor(stats["action"]["max"]).float())
    ckpt = tmp / "bc" / "pretrained_model"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    return data, ckpt


def test_dataset_transitions_match_the_recording_by_hand(mixed):
    import pandas as pd

    data, ckpt = mixed
    actor = DMPOActor.from_pretrained(ckpt, num_steps=1)
    td = load_transitions(data, actor)
    df = pd.concat([pd.read_parquet(p) for p in sorted((data / "data").rglob("*.parquet"))])
    df = df.sort_values(["episode_index", "frame_index"])
    state = np.stack(df["observation.state"]).astype(np.float32)
    action = np.stack(df["action"]).astype(np.float32)
    reward = np.stack(df["next.reward"]).ravel()
    success = np.stack(df["next.success"]).ravel().astype(bool)
    ep = df["episode_index"].to_numpy()
    norm = actor.preprocessor({"observation.state": torch.as_tensor(state), "action": torch.as_tensor(action)})
    s_n, a_n = norm["observation.state"].float(), norm["action"].float()
    expected = []
    for e in np.unique(ep):
        idx = np.flatnonzero(ep == e)
        L, ok = len(idx), bool(success[idx[-1]])
        for t in range(L):
            m = min(N, L - t)
            if t + m >= L and not ok:
                continue  # truncated: no next observation
            expected.append((idx, t, m, t + m >= L))
    assert len(td) == len(expected) and len(td) < len(df)  # the truncated tails of failed episodes are dropped
    n_success = sum(bool(success[np.flatnonzero(ep == e)[-1]]) for e in np.unique(ep))
    assert 0 < n_success < len(np.unique(ep))  # both kinds of episodes are in the data
    for j, (idx, t, m, ended) in enumerate(expected):
        def at(k, idx=idx):
            return idx[min(max(k, 0), len(idx) - 1)]

        hist = torch.stack([s_n[at(t - 1)], s_n[at(t)]])
        torch.testing.assert_close(td["observation.state"][j], hist)
        torch.testing.assert_close(td["action"][j], torch.stack([a_n[at(t + r)] for r in range(N)]))
        torch.testing.assert_close(td["action_chunk"][j], torch.stack([a_n[at(t - 1 + r)] for r in range(H)]))
        nxt = min(t + m, len(idx) - 1)
        torch.testing.assert_close(td["next", "observation.state"][j], torch.stack([s_n[at(nxt - 1)], s_n[at(nxt)]]))
        assert float(td["next", "reward"][j]) == pytest.approx(float(reward[idx[t:t + m]].sum()))
        assert bool(td["next", "done"][j]) == ended and bool(td["next", "terminated"][j]) == ended
    # sparse: one rewarded frame per successful episode, inside the N transitions that start on its last N frames
    assert float(td["next", "reward"].sum()) == N * n_success


def test_dataset_without_rewards_is_refused_with_the_columns_named(reach_dataset):
    policy, pre, post = tiny_dmpo_policy(4, 2, horizon=H, n_action_steps=N, seed=0)
    actor = DMPOActor(policy, preprocessor=pre, postprocessor=post)
    with pytest.raises(KeyError, match=r"next\.reward.*dmpo-record --reward=sparse"):
        load_transitions(reach_dataset, actor)


def test_dataset_of_another_task_is_refused_naming_the_dataset(mixed):
    data, _ = mixed
    policy, pre, post = tiny_dmpo_policy(7, 4, horizon=H, n_action_steps=N, seed=0)  # not the dataset's state
    actor = DMPOActor(policy, preprocessor=pre, postprocessor=post)
    with pytest.raises(ValueError, match=r"the dataset .*mixed does not fit the checkpoint: `observation.state` "
                                         r"is \(\d+,\) in the dataset, \(7,\) in the policy"):
        load_transitions(data, actor)


def _cfg(data: Path, ckpt: Path, out: Path, **kw) -> QLearnConfig:
    base = dict(checkpoint=str(ckpt), dataset_root=str(data), task=TASK, output_dir=str(out), offline_steps=20,
                online_env_steps=24, num_envs=2, env_steps_per_batch=12, batch_size=16, num_candidates=3,
                critic_hidden_dims=[16, 16], fql_hidden_dims=[16, 16], critic_warmup_steps=5, eval_every=20,
                eval_episodes=1, save_every=10, progress=False)
    base.update(kw)
    return QLearnConfig(**base)


def test_qlearn_offline_then_online_then_resume_writes_a_best_of_k_lerobot_checkpoint(mixed, tmp_path):
    data, ckpt = mixed
    out = tmp_path / "mfq"
    first = run(_cfg(data, ckpt, out, online_env_steps=0))
    assert first["grad_steps"] == 20 and first["env_steps"] == 0
    # a shared run folder with a pickle payload planted beside the checkpoint: resuming must not run it
    marker = tmp_path / "payload_ran"
    torch.save(_Payload(marker), out / "checkpoints" / "last" / "replay.pt")
    # continue online (resume with a larger budget), as the benchmark does
    second = run(_cfg(data, ckpt, out, resume=True, online_env_steps=24))
    assert not marker.exists()
    assert second["env_steps"] >= 24 and second["grad_steps"] > 20
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r["grad_steps"] for r in rows if not r.get("final")]
    assert steps == sorted(set(steps))  # one row per step, no repeat after the resume
    online = [r for r in rows if r.get("phase") == "online"]
    assert online and all(r["env_steps"] > 0 for r in online) and all("eval_success" in r for r in rows if r.get("final"))
    assert {"loss_actor", "loss_qvalue", "loss_alpha", "alpha", "mfi_loss", "q_policy"} <= set(online[-1])
    last = Path(second["checkpoint"])
    cfg = json.loads((last / "config.json").read_text())
    assert cfg["num_critics"] == 2 and cfg["num_action_candidates"] == 3 and cfg["critic_hidden_dims"] == [16, 16]
    replay = load_file(last.parent / "replay.safetensors")  # tensors only: nothing runs when it is read
    assert len(replay["action_chunk"]) > first["dataset_transitions"]  # the online transitions joined
    assert replay["action_chunk"].shape[1:] == (H, 4) and torch.isfinite(replay["action_chunk"]).all()
    assert {"next/reward", "next/done", "next/terminated"} <= set(replay)
    # the saved policy's critics are the trained ones
    state = torch.load(last.parent / "training_state.pt", weights_only=True)
    policy = DMPOPolicy.from_pretrained(last)
    for j, net in enumerate(policy.critic.nets):
        saved = state["loss"]["qvalue_network_params.module.mlp.0.weight"][j]
        assert torch.equal(net.mlp[0].weight, saved)
    assert (out / "curve.png").stat().st_size > 0


class _Payload:
    """Pickles to a call that writes ``marker``: what an attacker would plant in a shared run folder."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "ran"))


def test_qlearn_resume_with_a_damaged_replay_file_names_it(mixed, tmp_path):
    data, ckpt = mixed
    out = tmp_path / "mfq"
    run(_cfg(data, ckpt, out, online_env_steps=0, offline_steps=10, eval_every=0, eval_at_start=False))
    replay = out / "checkpoints" / "last" / "replay.safetensors"
    replay.write_bytes(replay.read_bytes()[:100])
    with pytest.raises(ValueError, match="replay.safetensors"):
        run(_cfg(data, ckpt, out, resume=True, offline_steps=20))
    replay.unlink()  # a run folder of an older version (replay.pt): refused, naming the file
    with pytest.raises(FileNotFoundError, match="replay.safetensors is missing"):
        run(_cfg(data, ckpt, out, resume=True, offline_steps=20))


def test_qlearn_fql_runs_the_same_loop_and_errors_name_the_fix(mixed, tmp_path):
    data, ckpt = mixed
    summary = run(_cfg(data, ckpt, tmp_path / "fql", algo="fql"))
    assert summary["env_steps"] >= 24 and Path(summary["checkpoint"], "model.safetensors").is_file()
    rows = [json.loads(x) for x in (tmp_path / "fql" / "metrics.jsonl").read_text().splitlines()]
    assert {"loss_flow", "loss_actor", "loss_qvalue"} <= set(rows[-2])
    with pytest.raises(FileExistsError, match="--resume=true"):
        run(_cfg(data, ckpt, tmp_path / "fql", algo="fql"))
    with pytest.raises(ValueError, match="--algo"):
        QLearnConfig(algo="sac")
    with pytest.raises(ValueError, match="--dataset_root"):
        run(_cfg(Path(""), ckpt, tmp_path / "x", dataset_root=""))
