"""The ``dmpo-qlearn`` loop: offline gradient steps on the dataset's transitions, then online with a TorchRL
collector, on the shared run machinery of :mod:`torchrl_ext.training` (see the package docstring)."""

from __future__ import annotations

from typing import Any

import torch

from .config import QLearnConfig
from .data import load_transitions

__all__ = ["run"]

REPLAY_FILE = "replay.safetensors"


def _param_groups(cfg: QLearnConfig, loss) -> list[dict[str, Any]]:
    groups = []
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    if cfg.algo == "fql":
        actor_params += [p for p in loss.flow_policy_params.values(True, True) if p.requires_grad]
    groups.append({"params": actor_params, "lr": cfg.fql_lr if cfg.algo == "fql" else cfg.actor_lr, "name": "actor"})
    groups.append({"params": list(loss.qvalue_network_params.values(True, True)), "lr": cfg.critic_lr,
                   "name": "critic"})
    if cfg.algo == "mfq" and not cfg.fixed_alpha:
        groups.append({"params": [loss.log_alpha], "lr": cfg.alpha_lr, "name": "alpha"})
    return groups


def _replay_tensors(buffer) -> dict[str, torch.Tensor]:
    """The buffer's transitions as flat ``{"a/b": tensor}`` (safetensors: nothing runs when it is read)."""
    data = buffer[: len(buffer)] if len(buffer) else None
    return {} if data is None else dict(data.flatten_keys("/").items())


def _replay_from(tensors: dict[str, torch.Tensor]):
    from tensordict import TensorDict

    flat = TensorDict(tensors, batch_size=[len(next(iter(tensors.values())))])
    return flat.unflatten_keys("/")


def run(cfg: QLearnConfig) -> dict[str, Any]:
    """Train offline then online; returns a summary (evaluations, counts, checkpoint path)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SoftUpdate

    from lerobot_dmpo.envs.tasks import held_out_seed

    from ..actors import DMPOActor
    from ..envs import executed_env_steps, make_dmpo_env
    from ..objectives import BestOfKActor, MeanFlowQLoss, export_critics, import_critics, make_dmpo_qvalue
    from ..training import RunDir, evaluate, plot_curve, progress_bar
    from .fql import FQLWeights, add_fql_keys, make_fql_parts

    torch.set_num_threads(cfg.torch_threads)
    if not cfg.resume:
        if not cfg.checkpoint:
            raise ValueError("--checkpoint is required (a dmpo pretrained_model/ folder or Hub id)")
        if not cfg.dataset_root:
            raise ValueError("--dataset_root is required (a LeRobotDataset recorded with dmpo-record --reward=sparse)")
        if not cfg.task:
            raise ValueError("--task is required (the env of the online phase and of the evaluation)")
    rd = RunDir.open(cfg, prog="dmpo-qlearn", config_name="qlearn_config.json", step_key="grad_steps")
    state = rd.state
    torch.manual_seed(cfg.seed)

    # the mfq actor continues from the last checkpoint on resume (its weights are also in the loss state)
    source = str(rd.last / "pretrained_model") if (state is not None and cfg.algo == "mfq") else cfg.checkpoint
    actor = DMPOActor.from_pretrained(source, device=cfg.device, num_steps=1, init_from_ema=state is None)
    if actor.config.generator != "meanflow":
        raise ValueError(f"dmpo-qlearn needs a generator='meanflow' checkpoint (one-step policy); {source} holds "
                         f"generator={actor.config.generator!r}")
    n_exec = actor.n_action_steps
    if cfg.algo == "mfq":
        hidden = cfg.critic_hidden_dims
        qvalue = make_dmpo_qvalue(actor, hidden_sizes=hidden, layer_norm=cfg.critic_layer_norm)
        loss = MeanFlowQLoss(actor, qvalue, num_qvalue_nets=cfg.num_critics,
                             num_candidates=cfg.num_candidates, alpha_init=cfg.alpha_init,
                             mfi_target_ratio=cfg.mfi_target_ratio, fixed_alpha=cfg.fixed_alpha,
                             q_aggregation=cfg.q_aggregation, normalize_q_loss=cfg.normalize_q_loss,
                             bc_weight=cfg.bc_weight, gamma=cfg.gamma ** n_exec)
        if state is None:
            import_critics(loss)  # a checkpoint that already holds critics continues with them
        acting = BestOfKActor(loss)
        eval_policies = {"eval": acting}
        eval_policies.update({f"eval_best_of_{k}": BestOfKActor(loss, num_candidates=k)
                              for k in cfg.eval_candidates if k != cfg.num_candidates})
        flatten = None
    else:
        loss, acting, flatten = make_fql_parts(cfg, actor)
        loss.make_value_estimator(gamma=cfg.gamma ** n_exec)
        eval_policies = {"eval": acting}
    updater = SoftUpdate(loss, tau=cfg.tau)
    optim = torch.optim.Adam(_param_groups(cfg, loss))

    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    grad_steps, env_steps = 0, 0
    if state is not None:
        loss.load_state_dict(state["loss"])
        optim.load_state_dict(state["optim"])
        grad_steps, env_steps = state["grad_steps"], state["env_steps"]
        buffer.extend(_replay_from(rd.load_tensors(REPLAY_FILE)))
        torch.set_rng_state(state["torch_rng"])
    else:
        data = load_transitions(cfg.dataset_root, actor, repo_id=cfg.dataset_repo_id or None)
        if cfg.algo == "fql":
            data = data.exclude("action_chunk")  # FQL's losses do not read the chunk (its student acts rows only)
        if len(data) > cfg.buffer_size:
            raise ValueError(f"the dataset has {len(data)} transitions but --buffer_size={cfg.buffer_size}")
        buffer.extend(data)
        rd.history["dataset_transitions"] = len(data)
    keys = list(buffer[:1].keys(True, True))  # what every transition holds (online batches are cut to it)

    eval_env = make_dmpo_env(cfg.task, actor, num_envs=1, reward=cfg.reward, device=cfg.device)
    eval_seed = held_out_seed(cfg.seed)

    def training_state() -> dict[str, Any]:
        return {"loss": loss.state_dict(), "optim": optim.state_dict(), "env_steps": env_steps}

    def save() -> Any:
        if cfg.algo == "mfq":
            export_critics(loss, num_candidates=cfg.num_candidates)
        weights = actor if cfg.algo == "mfq" else FQLWeights(loss)
        return rd.save(grad_steps, weights, training_state(), tensors={REPLAY_FILE: _replay_tensors(buffer)})

    def evaluate_now() -> dict[str, float]:
        loss.eval()
        try:
            return evaluate(eval_policies, eval_env, cfg.eval_episodes, eval_seed)
        finally:
            loss.train()

    if state is None and cfg.eval_at_start:
        ev = evaluate_now()
        rd.history["initial_eval"] = ev
        rd.log({"grad_steps": 0, "env_steps": 0, "phase": "offline", "wall_s": 0.0, **ev})

    def update() -> dict[str, float]:
        nonlocal grad_steps
        batch = buffer.sample().to(cfg.device)
        if flatten is not None:
            add_fql_keys(batch, flatten, actor)
        out = loss(batch)
        train_actor = grad_steps >= cfg.critic_warmup_steps
        total = out["loss_qvalue"]
        if train_actor:
            total = total + out["loss_actor"] + out.get("loss_flow", 0.0) + out.get("loss_alpha", 0.0)
        elif "loss_flow" in out.keys():
            total = total + out["loss_flow"]  # FQL's behaviour flow is plain BC: it trains from the start
        optim.zero_grad(set_to_none=True)
        total.backward()
        norms = {}
        for g in optim.param_groups:
            norms[g["name"]] = float(torch.nn.utils.clip_grad_norm_(g["params"], cfg.max_grad_norm))
        optim.step()
        updater.step()
        grad_steps += 1
        row = {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}
        row.update({f"grad_norm_{k}": v for k, v in norms.items()})
        return row

    def checkpoint_and_eval(row: dict[str, Any]) -> None:
        if cfg.eval_every and grad_steps % cfg.eval_every == 0:
            row.update(evaluate_now())
        row["wall_s"] = rd.wall()
        rd.log(row)
        if cfg.save_every and grad_steps % cfg.save_every == 0:
            save()

    total_bar = cfg.offline_steps + int(cfg.online_env_steps * cfg.updates_per_decision / n_exec)
    with progress_bar(total=total_bar, initial=grad_steps, unit="update", enabled=cfg.progress,
                      desc=f"dmpo-qlearn {cfg.algo}") as bar:
        # offline
        while grad_steps < cfg.offline_steps:
            row = {"phase": "offline", **update()}
            row.update(grad_steps=grad_steps, env_steps=env_steps)
            checkpoint_and_eval(row)
            bar.advance(1)
            bar.set_postfix({k: f"{row[k]:.3g}" for k in ("loss_qvalue", "loss_actor", "alpha", "mfi_loss",
                                                        "eval_success") if k in row})
        # online
        if env_steps < cfg.online_env_steps:
            env = make_dmpo_env(cfg.task, actor, num_envs=cfg.num_envs, reward=cfg.reward, device=cfg.device)
            env.set_seed(cfg.seed + 10_000 + grad_steps)  # training envs: seeds disjoint from eval and recording
            frames = max(cfg.num_envs, (cfg.env_steps_per_batch // n_exec) // cfg.num_envs * cfg.num_envs)
            collector = Collector(env, acting, frames_per_batch=frames, total_frames=-1, device=cfg.device,
                                  trust_policy=True)
            try:
                for data in collector:
                    steps = executed_env_steps(data)
                    env_steps += steps
                    flat = data.reshape(-1)
                    buffer.extend(flat.select(*keys).cpu())
                    done = flat["next", "done"].squeeze(-1)
                    train = {}
                    if done.any():
                        train = {"train_success": float(flat["next", "is_success"].squeeze(-1)[done].float().mean()),
                                 "train_episodes": int(done.sum())}
                    for _ in range(max(1, round(cfg.updates_per_decision * flat.numel()))):
                        row = {"phase": "online", **update()}
                        row.update(grad_steps=grad_steps, env_steps=env_steps, **train)
                        train = {}
                        checkpoint_and_eval(row)
                        bar.advance(1)
                    bar.set_postfix({"env_steps": env_steps, **{k: f"{row[k]:.3g}" for k in
                                                                ("loss_qvalue", "alpha", "eval_success") if k in row}})
                    if env_steps >= cfg.online_env_steps:
                        break
            finally:
                collector.shutdown()
                if not env.is_closed:
                    env.close()
    final_eval = evaluate_now()
    rd.history["final_eval"] = final_eval
    rd.log({"grad_steps": grad_steps, "env_steps": env_steps, "final": True, "wall_s": rd.wall(), **final_eval})
    ckpt = save()
    plot_curve(rd.metrics_file, rd.path / "curve.png", x="grad_steps", title="dmpo-qlearn: held-out evaluation")
    eval_env.close()
    policy_dir = "pretrained_model" if cfg.algo == "mfq" else "policy"
    summary = {"initial_eval": rd.history.get("initial_eval"), "final_eval": final_eval, "grad_steps": grad_steps,
               "env_steps": env_steps, "dataset_transitions": rd.history.get("dataset_transitions"),
               "eval_seeds": [eval_seed, eval_seed + cfg.eval_episodes - 1], "wall_s": rd.wall(),
               "checkpoint": str(ckpt / policy_dir)}
    rd.write_summary(summary)
    return summary
