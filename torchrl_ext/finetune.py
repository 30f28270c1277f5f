"""``dmpo-finetune``: PPO fine-tuning of a ``dmpo`` LeRobot checkpoint with TorchRL.

    dmpo-finetune --checkpoint=outputs/bc/checkpoints/last/pretrained_model --task=FetchReach-v4 \\
        --output_dir=outputs/ppo --total_env_steps=100000

Collector (TorchRL) -> GAE -> :class:`~torchrl_ext.objectives.dmpo.DMPOLoss` (clipped PPO + BC to
the frozen BC policy + optional dispersive term), separate Adam optimisers for actor and critic,
grad clipping, critic warm-up (the first ``critic_warmup_iters`` iterations train the critic
only), target-KL early stopping of the PPO epochs, periodic deterministic evaluation.

Time is counted in *env steps*; one policy decision (a "macro step", what the collector counts)
executes ``n_action_steps`` env steps, and GAE discounts macro steps with
``gamma ** n_action_steps`` (rewards of a chunk are summed).

Outputs under ``--output_dir``::

    checkpoints/<iteration>/pretrained_model/   LeRobot checkpoint (config.json, model.safetensors,
                                                policy_{pre,post}processor*): DMPOPolicy.from_pretrained
                                                and `lerobot-eval --policy.path=...` load it
    checkpoints/<iteration>/training_state.pt   actor, critic, optimisers, loss state (frozen
                                                reference, BC schedule), counters, RNG
    checkpoints/last -> <iteration>             the last complete checkpoint (updated atomically)
    metrics.jsonl, curve.png                    one JSON line per iteration; eval curve

``--resume=true --output_dir=DIR`` continues from ``DIR/checkpoints/last`` with the run's saved
options (``finetune_config.json``); options given on the command line override them (e.g. a larger
``--total_env_steps``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

__all__ = ["FinetuneConfig", "evaluate", "main", "run", "save_lerobot_checkpoint"]


@dataclass
class FinetuneConfig:
    """Options of ``dmpo-finetune`` (``--name=value`` on the command line)."""

    checkpoint: str = ""  # BC checkpoint: a pretrained_model/ folder or a Hub repo id
    task: str = ""  # registry task (lerobot_dmpo.envs.tasks: PickCube-v1, FetchPickAndPlace-v4, ...) or "toy_reach"
    output_dir: str = "outputs/dmpo_finetune"
    resume: bool = False
    seed: int = 0
    device: str = "cpu"
    torch_threads: int = 1

    # environments
    num_envs: int = 16
    parallel: bool = False  # ParallelEnv (processes) instead of SerialEnv
    max_episode_steps: int | None = None  # default: the task's
    num_inference_steps: int | None = None  # sampler steps K (default: the checkpoint's)
    exploration_sigma_min: float | None = None  # exploration std bounds (default: the checkpoint's)
    exploration_sigma_max: float | None = None

    # PPO
    total_env_steps: int = 100_000
    env_steps_per_batch: int = 2048  # env steps collected per iteration (all envs together)
    num_epochs: int = 10
    minibatch_size: int = 256  # decisions (macro steps) per minibatch
    actor_lr: float = 5e-6  # small: one Adam step at 1e-4 already moves the KL far past the target
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per env step
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.0
    loss_critic_type: str = "l2"
    normalize_advantage: bool = True
    reward_scale: float = 1.0
    target_kl: float | None = 0.1  # stop the epochs once approx_kl > 1.5 * target_kl
    max_grad_norm: float = 1.0
    critic_warmup_iters: int = 3

    # regularisers
    bc_schedule: str = "exponential"  # constant | linear | exponential
    bc_coeff: float = 0.1
    bc_final: float = 0.0
    bc_decay_iters: int = 50  # linear: iterations to reach bc_final
    bc_rate: float = 0.95  # exponential: factor per iteration
    dispersive_coeff: float = 0.0

    # evaluation / checkpoints
    eval_every: int = 5  # iterations (0: only at start and end)
    eval_episodes: int = 20
    save_every: int = 10  # iterations (the final state is always saved)
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("num_envs", "env_steps_per_batch", "num_epochs", "minibatch_size", "total_env_steps",
                     "eval_episodes", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")


# ----------------------------------------------------------------------------- checkpoints
def save_lerobot_checkpoint(actor, path: str | os.PathLike) -> Path:
    """Save the fine-tuned policy as a LeRobot checkpoint (config, safetensors, processors).

    Copies the trained weights into the EMA copy first (``sync_ema_from_model``), since LeRobot
    acts with the EMA weights, and records the actor's sampler steps as ``num_inference_steps``
    so the checkpoint samples the way it was fine-tuned.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    policy = actor.policy
    policy.config.num_inference_steps = actor.num_steps
    policy.sync_ema_from_model()
    policy.save_pretrained(path)
    if actor.preprocessor is not None:
        actor.preprocessor.save_pretrained(path)
    if actor.postprocessor is not None:
        actor.postprocessor.save_pretrained(path)
    return path


def _save_checkpoint(out_dir: Path, iteration: int, actor, training_state: dict[str, Any]) -> Path:
    """Write ``checkpoints/<iteration>`` completely, then point ``checkpoints/last`` at it."""
    ckpt_root = out_dir / "checkpoints"
    final = ckpt_root / f"{iteration:06d}"
    tmp = ckpt_root / f".tmp_{iteration:06d}"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_lerobot_checkpoint(actor, tmp / "pretrained_model")
    torch.save(training_state, tmp / "training_state.pt")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = ckpt_root / ".last_tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, ckpt_root / "last")
    return final


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(actor, env, num_episodes: int, seed: int) -> dict[str, float]:
    """Evaluate the actor on an unbatched env, episode ``i`` on env seed ``seed + i``:

    * ``eval_success`` / ``eval_return``: deterministic (a DMPO actor: ``e = 0`` and no exploration
      noise; any other TorchRL actor: its deterministic action, e.g. a Gaussian's mean);
    * for a :class:`~torchrl_ext.actors.DMPOActor` also ``eval_sampled_success`` /
      ``eval_sampled_return``: as ``lerobot-eval`` runs the saved checkpoint, ``e ~ N(0, I)`` (seeded
      per episode from its own generator, so the training RNG stream does not depend on how often one
      evaluates) and no exploration noise.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from .actors import DMPOActor, SampledNoisePolicy

    out: dict[str, float] = {}
    modes = (("eval", False), ("eval_sampled", True)) if isinstance(actor, DMPOActor) else (("eval", False),)
    for prefix, sampled in modes:
        successes, returns, lengths = [], [], []
        for i in range(num_episodes):
            env.set_seed(seed + i)
            if sampled:
                policy = SampledNoisePolicy(actor, torch.Generator().manual_seed(seed + i))
                ro = env.rollout(100_000, policy, break_when_any_done=True)
            else:
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    ro = env.rollout(100_000, actor, break_when_any_done=True)
            successes.append(bool(ro["next", "is_success"].any()))
            returns.append(float(ro["next", "reward"].sum()))
            lengths.append(int(ro.shape[-1]))
        out[f"{prefix}_success"] = sum(successes) / len(successes)
        out[f"{prefix}_return"] = sum(returns) / len(returns)
        out[f"{prefix}_decisions"] = sum(lengths) / len(lengths)
    return out


def _episode_stats(data) -> dict[str, float]:
    done = data["next", "done"].squeeze(-1)
    if not done.any():
        return {}
    return {
        "train_return": float(data["next", "episode_reward"].squeeze(-1)[done].mean()),
        "train_success": float(data["next", "is_success"].squeeze(-1)[done].float().mean()),
        "train_episodes": int(done.sum()),
    }


def plot_curve(metrics_file: Path, out_png: Path) -> None:
    """Eval success rate and return against env steps (from ``metrics.jsonl``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    by_step = {r["env_steps"]: r for r in rows if "eval_success" in r}  # the final eval may repeat the last
    if not by_step:
        return
    x = sorted(by_step)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for prefix, label in (("eval_sampled", "e ~ N(0, I), as lerobot-eval"), ("eval", "deterministic, e = 0")):
        if f"{prefix}_success" not in by_step[x[0]]:
            continue
        ax[0].plot(x, [100 * by_step[k][f"{prefix}_success"] for k in x], marker="o", label=label)
        ax[1].plot(x, [by_step[k][f"{prefix}_return"] for k in x], marker="o", label=label)
    ax[0].set(xlabel="env steps", ylabel="eval success (%)", ylim=(-2, 102))
    ax[1].set(xlabel="env steps", ylabel="eval return")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        a.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    fig.suptitle("dmpo-finetune: held-out evaluation without exploration noise", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- training
def _truncate_metrics(metrics_file: Path, iteration: int) -> None:
    """Drop the rows logged after the checkpoint a run resumes from (and the old final row), so
    the iterations that are run again do not appear twice."""
    keep = []
    for line in metrics_file.read_text().splitlines():
        row = json.loads(line)
        if row.get("iteration", 0) <= iteration and not row.get("final"):
            keep.append(line)
    tmp = metrics_file.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, metrics_file)


def _build(cfg: FinetuneConfig, checkpoint: str, init_from_ema: bool):
    from torchrl.objectives.value import GAE

    from .actors import DMPOActor, make_dmpo_critic
    from .envs import make_dmpo_env
    from .objectives.dmpo import BCSchedule, DMPOLoss

    sigma = (cfg.exploration_sigma_min, cfg.exploration_sigma_max)
    actor = DMPOActor.from_pretrained(checkpoint, device=cfg.device, num_steps=cfg.num_inference_steps,
                                      init_from_ema=init_from_ema)
    if sigma != (None, None):
        lo = sigma[0] if sigma[0] is not None else actor.config.exploration_sigma_min
        hi = sigma[1] if sigma[1] is not None else actor.config.exploration_sigma_max
        actor.set_exploration_bounds(lo, hi)
    critic = make_dmpo_critic(actor).to(cfg.device)
    env = make_dmpo_env(cfg.task, actor, num_envs=cfg.num_envs, parallel=cfg.parallel,
                        max_episode_steps=cfg.max_episode_steps, device=cfg.device)
    eval_env = make_dmpo_env(cfg.task, actor, num_envs=1, max_episode_steps=cfg.max_episode_steps,
                             device=cfg.device)
    schedule = BCSchedule(cfg.bc_schedule, initial=cfg.bc_coeff, final=cfg.bc_final,
                          num_steps=cfg.bc_decay_iters, rate=cfg.bc_rate)
    loss = DMPOLoss(
        actor, critic, bc_schedule=schedule, dispersive_coeff=cfg.dispersive_coeff,
        clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff, loss_critic_type=cfg.loss_critic_type,
        normalize_advantage=cfg.normalize_advantage, critic_coeff=1.0,
    )
    gamma = cfg.gamma ** actor.n_action_steps
    gae = GAE(gamma=gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    actor_params = [p for p in actor.parameters() if p.requires_grad]
    critic_params = [p for p in critic.parameters() if p.requires_grad]
    actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr)
    critic_opt = torch.optim.Adam(critic_params, lr=cfg.critic_lr)
    return actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt


def run(cfg: FinetuneConfig) -> dict[str, Any]:
    """Fine-tune; returns a summary with the evaluation before and after (and the output paths)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from tqdm.auto import tqdm

    from lerobot_dmpo.envs.tasks import held_out_seed

    from .envs import executed_env_steps

    torch.set_num_threads(cfg.torch_threads)
    out_dir = Path(cfg.output_dir)
    last = out_dir / "checkpoints" / "last"
    state = None
    if cfg.resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume=true but {last} does not exist; nothing to resume in {out_dir}")
        state_file = last / "training_state.pt"
        try:
            state = torch.load(state_file, weights_only=False)
        except (RuntimeError, EOFError, OSError, pickle.UnpicklingError) as e:
            raise ValueError(
                f"cannot read {state_file} ({e}); the last checkpoint is damaged: point {last} at an "
                "earlier checkpoints/<iteration> folder, or start a new run in another --output_dir"
            ) from e
        checkpoint = str(last / "pretrained_model")
    else:
        if not cfg.checkpoint:
            raise ValueError("--checkpoint is required (a dmpo pretrained_model/ folder or Hub id)")
        if not cfg.task:
            from lerobot_dmpo.envs.tasks import list_tasks

            raise ValueError(f"--task is required: one of {list_tasks()} or 'toy_reach' (no simulator)")
        if last.exists():
            raise FileExistsError(
                f"{out_dir} already holds a fine-tuning run; pass --resume=true to continue it or choose "
                "another --output_dir"
            )
        checkpoint = cfg.checkpoint
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)

    actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt = _build(cfg, checkpoint, init_from_ema=state is None)
    iteration, env_steps, history = 0, 0, {}
    if state is not None:
        loss.load_state_dict(state["loss"])  # actor + critic weights, frozen reference, BC schedule
        actor_opt.load_state_dict(state["actor_opt"])
        critic_opt.load_state_dict(state["critic_opt"])
        iteration, env_steps = state["iteration"], state["env_steps"]
        history = state.get("history", {})
        torch.set_rng_state(state["torch_rng"])
    else:
        (out_dir / "finetune_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    n_exec = actor.n_action_steps
    frames_per_batch = max(cfg.num_envs, (cfg.env_steps_per_batch // n_exec) // cfg.num_envs * cfg.num_envs)
    minibatch = min(cfg.minibatch_size, frames_per_batch)
    num_minibatches = max(1, frames_per_batch // minibatch)
    remaining = cfg.total_env_steps - env_steps
    metrics_file = out_dir / "metrics.jsonl"
    if state is not None and metrics_file.is_file():
        _truncate_metrics(metrics_file, iteration)

    def log(row: dict[str, Any]) -> None:
        with open(metrics_file, "a") as f:
            f.write(json.dumps(row) + "\n")

    def training_state() -> dict[str, Any]:
        return {
            "loss": loss.state_dict(), "actor_opt": actor_opt.state_dict(), "critic_opt": critic_opt.state_dict(),
            "iteration": iteration, "env_steps": env_steps, "history": history,
            "torch_rng": torch.get_rng_state(), "config": dataclasses.asdict(cfg),
        }

    eval_seed = held_out_seed(cfg.seed)  # disjoint from the demonstrations' and the training envs' seeds
    if state is None:
        ev = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
        history["initial_eval"] = ev
        log({"iteration": 0, "env_steps": 0, **ev})

    summary: dict[str, Any] = {"initial_eval": history.get("initial_eval")}
    if remaining > 0:
        env.set_seed(cfg.seed + iteration)
        # Collect until the executed env steps reach the budget (chunks cut short by an episode's end
        # execute fewer than n_action_steps, so the number of batches is not known in advance).
        collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device)
        buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                              batch_size=minibatch)
        bar = tqdm(total=cfg.total_env_steps, initial=env_steps, unit="step", disable=not cfg.progress,
                   dynamic_ncols=True, desc="dmpo-finetune")
        t_iter = time.perf_counter()
        try:
            for data in collector:
                iteration += 1
                steps = executed_env_steps(data)
                env_steps += steps
                if cfg.reward_scale != 1.0:
                    data["next", "reward"] = data["next", "reward"] * cfg.reward_scale
                with torch.no_grad():
                    gae(data)
                row: dict[str, Any] = {"iteration": iteration, "env_steps": env_steps, **_episode_stats(data)}
                buffer.empty()
                buffer.extend(data.reshape(-1))
                train_actor = iteration > cfg.critic_warmup_iters
                stats: dict[str, list[float]] = {}
                stopped_early = False
                epochs_done = 0
                for _ in range(cfg.num_epochs):
                    for _ in range(num_minibatches):
                        mb = buffer.sample()
                        out = loss(mb)
                        kl = float(out["approx_kl"])
                        if train_actor and cfg.target_kl is not None and kl > 1.5 * cfg.target_kl:
                            stopped_early = True
                            break
                        critic_loss = out["loss_critic"]
                        actor_loss = out["loss_objective"] + out["loss_bc"]
                        if "loss_entropy" in out.keys():
                            actor_loss = actor_loss + out["loss_entropy"]
                        actor_loss = actor_loss + out["loss_dispersive"]  # 0 while its coefficient is 0
                        actor_opt.zero_grad(set_to_none=True)
                        critic_opt.zero_grad(set_to_none=True)
                        (critic_loss + actor_loss if train_actor else critic_loss).backward()
                        torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
                        critic_opt.step()
                        if train_actor:
                            gn = torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
                            actor_opt.step()
                            stats.setdefault("actor_grad_norm", []).append(float(gn))
                        for key in ("approx_kl", "kl_approx", "clip_fraction", "explained_variance", "loss_critic",
                                    "loss_objective", "loss_bc", "bc_mse", "entropy", "ESS"):
                            if key in out.keys():
                                stats.setdefault(key, []).append(float(out[key].detach().mean()))
                    if stopped_early:
                        break
                    epochs_done += 1
                if train_actor:
                    loss.step_schedule()
                row.update({k: sum(v) / len(v) for k, v in stats.items()})
                row.update({"epochs": epochs_done, "early_stop": stopped_early, "actor_trained": train_actor,
                            "bc_coeff": float(loss.bc_coeff)})
                now = time.perf_counter()
                row["fps"] = steps / max(now - t_iter, 1e-9)
                if cfg.eval_every and iteration % cfg.eval_every == 0:
                    row.update(evaluate(actor, eval_env, cfg.eval_episodes, eval_seed))
                t_iter = time.perf_counter()
                log(row)
                bar.update(steps)
                bar.set_postfix({k: f"{row[k]:.3g}" for k in ("train_return", "train_success", "eval_success",
                                                            "eval_sampled_success",
                                                            "approx_kl", "clip_fraction", "explained_variance",
                                                            "loss_critic", "fps") if k in row})
                if cfg.save_every and iteration % cfg.save_every == 0:
                    _save_checkpoint(out_dir, iteration, actor, training_state())
                if env_steps >= cfg.total_env_steps:
                    break
        finally:
            bar.close()
            collector.shutdown()
    final_eval = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
    log({"iteration": iteration, "env_steps": env_steps, "final": True, **final_eval})
    history["final_eval"] = final_eval
    ckpt = _save_checkpoint(out_dir, iteration, actor, training_state())
    plot_curve(metrics_file, out_dir / "curve.png")
    eval_env.close()
    if not env.is_closed:
        env.close()
    summary.update({"final_eval": final_eval, "iteration": iteration, "env_steps": env_steps,
                    "checkpoint": str(ckpt / "pretrained_model")})
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _cli_value(args: list[str], name: str) -> str | None:
    value = None
    for i, a in enumerate(args):
        if a.startswith(f"--{name}="):
            value = a.split("=", 1)[1]
        elif a == f"--{name}" and i + 1 < len(args):
            value = args[i + 1]
    return value


def main(argv: list[str] | None = None) -> None:
    import draccus

    import lerobot_dmpo  # noqa: F401  (registers the dmpo policy type)

    args = list(sys.argv[1:] if argv is None else argv)
    config_path = None
    if _cli_value(args, "resume") in ("true", "True", "1"):
        # Resuming: the run's saved options are the defaults, the command line overrides them.
        saved = Path(_cli_value(args, "output_dir") or FinetuneConfig.output_dir) / "finetune_config.json"
        if saved.is_file():
            config_path = str(saved)
    cfg = draccus.parse(FinetuneConfig, config_path=config_path, args=args)
    summary = run(cfg)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
