"""The ``dmpo-finetune`` loop: checkpoint -> actor, critic, loss -> TorchRL collector -> GAE -> PPO epochs ->
held-out evaluation -> checkpoints (see the package docstring), on the shared run machinery of
:mod:`torchrl_ext.training`."""

from __future__ import annotations

import functools
import time
import warnings
from typing import Any

import torch

from ..algos import get_algorithm
from .collectors import ActorSpec, gaussian_worker_policy, make_multi_collector, worker_factories
from .config import FinetuneConfig

__all__ = ["run"]


def _build_gaussian(cfg: FinetuneConfig, obs_norm):
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from ..actors import make_gaussian_actor
    from ..envs import make_gaussian_envs

    env, eval_env, info = make_gaussian_envs(cfg.task, num_envs=cfg.num_envs, seed=cfg.seed,
                                             norm_steps=cfg.gaussian_norm_steps, parallel=cfg.parallel,
                                             max_episode_steps=cfg.max_episode_steps, device=cfg.device,
                                             obs_norm=obs_norm)
    obs_key, obs_dim = info["obs_key"], int(info["loc"].shape[-1])
    actor = make_gaussian_actor(obs_key, obs_dim, env.action_spec)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[256, 256],
                               activation_class=torch.nn.Tanh), in_keys=[obs_key])
    loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_bonus=cfg.entropy_coeff > 0,
                       entropy_coeff=cfg.entropy_coeff if cfg.entropy_coeff > 0 else None, critic_coeff=1.0,
                       loss_critic_type=cfg.loss_critic_type, normalize_advantage=cfg.normalize_advantage)
    gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr, eps=1e-5)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr, eps=1e-5)
    if cfg.collector != "single":
        n = cfg.envs_per_worker
        if not env.is_closed:  # the workers step their own envs (a batched env not started yet is "closed")
            env.close()
        env = None
        info["worker_env_fn"] = functools.partial(info["make_env"], n, cfg.parallel)
        info["worker_policy_fn"] = functools.partial(gaussian_worker_policy, obs_key, obs_dim,
                                                     eval_env.action_spec, n)
    return actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt, info


def gpu_sim_factory(cfg: FinetuneConfig, actor):
    """``--sim_backend=physx_cuda``: a factory of :class:`~torchrl_ext.maniskill_vec.ManiSkillVecEnv` with
    ``cfg.num_envs`` sub-envs of the ManiSkill task (pixels when the policy has image inputs)."""
    from lerobot_dmpo.envs.tasks import get_task

    from ..maniskill_vec import ManiSkillVecEnv

    if get_task(cfg.task).suite != "maniskill":
        raise ValueError(f"--sim_backend=physx_cuda needs a ManiSkill task; {cfg.task} is simulated on CPU only")
    images = actor.config.image_features
    size = next(iter(images.values())).shape[-1] if images else 64
    return functools.partial(ManiSkillVecEnv, cfg.task, cfg.num_envs, sim_backend="physx_cuda",
                             obs_type="pixels_agent_pos" if images else "state", image_size=int(size),
                             max_episode_steps=cfg.max_episode_steps, device=cfg.device)


def _build(cfg: FinetuneConfig, checkpoint: str | None, init_from_ema: bool, obs_norm=None):
    algo = get_algorithm(cfg.algo)
    if algo.build_actor is None:  # from scratch (TorchRL's Gaussian PPO)
        return _build_gaussian(cfg, obs_norm)
    from torchrl.objectives.value import GAE

    from ..critics import make_dmpo_critic
    from ..envs import make_dmpo_env

    ppo_kwargs = {"clip_epsilon": cfg.clip_epsilon, "loss_critic_type": cfg.loss_critic_type,
                  "normalize_advantage": cfg.normalize_advantage, "critic_coeff": 1.0}
    spec = ActorSpec.from_config(cfg, checkpoint)
    actor = spec.build(init_from_ema=init_from_ema)
    critic = make_dmpo_critic(actor).to(cfg.device)
    extra: dict[str, Any] = {}
    if cfg.sim_backend == "physx_cuda":  # one ManiSkill GPU simulation of all the envs, batched in this process
        env = make_dmpo_env(gpu_sim_factory(cfg, actor), actor, device=cfg.device)
    elif cfg.collector == "single":
        env = make_dmpo_env(cfg.task, actor, num_envs=cfg.num_envs, parallel=cfg.parallel,
                            max_episode_steps=cfg.max_episode_steps, device=cfg.device)
    else:  # the workers build their envs (and actor) from the checkpoint
        env = None
        extra["worker_env_fn"], extra["worker_policy_fn"] = worker_factories(
            spec, cfg.task, num_envs=cfg.envs_per_worker, parallel=cfg.parallel,
            max_episode_steps=cfg.max_episode_steps, device=cfg.device)
    eval_env = make_dmpo_env(cfg.task, actor, num_envs=1, max_episode_steps=cfg.max_episode_steps,
                             device=cfg.device)
    loss = algo.build_loss(cfg, actor, critic, **ppo_kwargs)
    gamma = cfg.gamma ** actor.n_action_steps
    gae = GAE(gamma=gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    actor_params = [p for p in actor.parameters() if p.requires_grad]
    critic_params = [p for p in critic.parameters() if p.requires_grad]
    actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr)
    critic_opt = torch.optim.Adam(critic_params, lr=cfg.critic_lr)
    return actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt, extra


def run(cfg: FinetuneConfig) -> dict[str, Any]:
    """Fine-tune; returns a summary with the evaluation before and after (and the output paths)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

    from lerobot_dmpo.envs.tasks import held_out_seed

    from ..envs import executed_env_steps
    from ..ppo import PPOUpdateConfig, check_finite, episode_stats, ppo_update
    from ..training import RunDir, evaluate, plot_curve, progress_bar

    torch.set_num_threads(cfg.torch_threads)
    algo = get_algorithm(cfg.algo)
    if not cfg.resume:
        if cfg.algo == "gaussian" and cfg.checkpoint:
            raise ValueError("--algo=gaussian trains TorchRL's Gaussian policy from scratch; drop --checkpoint")
        if not cfg.checkpoint and cfg.algo != "gaussian":
            raise ValueError("--checkpoint is required (a dmpo pretrained_model/ folder or Hub id)")
        if not cfg.task:
            from lerobot_dmpo.envs.tasks import list_tasks

            raise ValueError(f"--task is required: one of {list_tasks()} or 'toy_reach' (no simulator)")
    rd = RunDir.open(cfg, prog="dmpo-finetune", config_name="finetune_config.json", step_key="iteration")
    state = rd.state
    if state is not None:
        checkpoint = None if cfg.algo == "gaussian" else str(rd.last / "pretrained_model")
    else:
        checkpoint = cfg.checkpoint
    torch.manual_seed(cfg.seed)

    obs_norm = (state["obs_loc"], state["obs_scale"]) if state is not None and "obs_loc" in state else None
    actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt, extra = _build(
        cfg, checkpoint, init_from_ema=state is None, obs_norm=obs_norm)
    iteration, env_steps = 0, int(extra.get("probe_steps", 0))
    if state is not None:
        loss.load_state_dict(state["loss"])  # actor + critic weights, frozen reference, BC schedule
        actor_opt.load_state_dict(state["actor_opt"])
        critic_opt.load_state_dict(state["critic_opt"])
        iteration, env_steps = state["iteration"], state["env_steps"]
        torch.set_rng_state(state["torch_rng"])

    n_exec = getattr(actor, "n_action_steps", 1)  # env steps per decision (1 for the Gaussian baseline)
    # decisions per batch: a multiple of the envs that collect one batch (all of them; one worker's for
    # multi_async), and no more than the whole budget (a run shorter than one batch is not rounded up to
    # it); from the total, not what is left, so a resumed run collects the batches of the uninterrupted one
    batch_envs = cfg.envs_per_worker if cfg.collector == "multi_async" else cfg.num_envs
    per_batch = min(cfg.env_steps_per_batch, cfg.total_env_steps) // n_exec
    frames_per_batch = max(batch_envs, per_batch // batch_envs * batch_envs)
    minibatch = min(cfg.minibatch_size, frames_per_batch)
    update_cfg = PPOUpdateConfig(num_epochs=cfg.num_epochs, minibatch_size=minibatch, target_kl=cfg.target_kl,
                                 max_grad_norm=cfg.max_grad_norm)
    remaining = cfg.total_env_steps - env_steps
    spec_env = env if env is not None else eval_env  # same transforms and keys
    finite_keys = [spec_env.reward_key, spec_env.action_key, *spec_env.observation_spec.keys(True, True)]
    multi = cfg.collector != "single"

    def training_state() -> dict[str, Any]:
        return {
            "loss": loss.state_dict(), "actor_opt": actor_opt.state_dict(), "critic_opt": critic_opt.state_dict(),
            "env_steps": env_steps,
            **({"obs_loc": extra["loc"], "obs_scale": extra["scale"]} if "loc" in extra else {}),
        }

    eval_seed = held_out_seed(cfg.seed)  # disjoint from the demonstrations' and the training envs' seeds
    if state is None:
        ev = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
        rd.history["initial_eval"] = ev
        rd.log({"iteration": 0, "env_steps": 0, "wall_s": 0.0, **ev})

    summary: dict[str, Any] = {"initial_eval": rd.history.get("initial_eval")}
    if remaining > 0:
        # Collect until the executed env steps reach the budget (chunks cut short by an episode's end
        # execute fewer than n_action_steps, so the number of batches is not known in advance).
        if multi:
            if cfg.collector == "multi_async" and cfg.save_every:
                warnings.warn("--collector=multi_async: a run resumed from a checkpoint does not repeat the "
                              "uninterrupted one (batches arrive in worker-timing order, from possibly stale "
                              "weights); use multi_sync for reproducible resumes", stacklevel=2)
            collector = make_multi_collector(
                cfg.collector, actor, extra["worker_env_fn"], extra["worker_policy_fn"],
                num_workers=cfg.collector_workers, frames_per_batch=frames_per_batch,
                envs_per_worker=cfg.envs_per_worker, device=cfg.device, num_threads=cfg.torch_threads,
                start_method=cfg.collector_start_method)
            try:
                # seeds the workers' envs (consecutive seeds across workers, as SerialEnv does across envs)
                # and their torch / numpy RNGs (exploration noise), then resets them
                collector.set_seed(cfg.seed + iteration)
            except BaseException:
                collector.shutdown()
                raise
        else:
            env.set_seed(cfg.seed + iteration)
            collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device)
        pushes = 0  # weight versions sent to the workers (multi collectors)
        buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                              batch_size=minibatch)
        t_iter = time.perf_counter()
        try:
            with progress_bar(total=cfg.total_env_steps, initial=env_steps, unit="step", enabled=cfg.progress,
                              desc="dmpo-finetune") as bar:
                for data in collector:
                    t_collected = time.perf_counter()
                    iteration += 1
                    check_finite(data, finite_keys, iteration=iteration)
                    steps = executed_env_steps(data)
                    env_steps += steps
                    if cfg.reward_scale != 1.0:
                        data["next", "reward"] = data["next", "reward"] * cfg.reward_scale
                    with torch.no_grad():
                        gae(data)
                    row: dict[str, Any] = {"iteration": iteration, "env_steps": env_steps, **episode_stats(data)}
                    if multi and ("next", "policy_version") in data.keys(True):
                        # the workers' tag at each env step (the root entry of a batch's first step is the tag
                        # of the step before it, so it can predate a push made between two batches)
                        row["policy_lag"] = pushes - int(data["next", "policy_version"].min())
                    train_actor = iteration > cfg.critic_warmup_iters
                    row.update(ppo_update(loss, data, buffer, actor_opt, critic_opt, update_cfg,
                                          train_actor=train_actor))
                    if multi:
                        # the workers act with private copies: send them the new version (atomic: each worker
                        # swaps it in between two policy calls; this returns once every worker has it)
                        collector.update_policy_weights_()
                        pushes += 1
                    if algo.bc_schedule:
                        if train_actor:
                            loss.step_schedule()
                        row["bc_coeff"] = float(loss.bc_coeff)
                    now = time.perf_counter()
                    row["fps"] = steps / max(now - t_iter, 1e-9)
                    # where an iteration's time goes: the collector (env steps + acting), then GAE + PPO epochs
                    row["collect_s"], row["update_s"] = t_collected - t_iter, now - t_collected
                    if cfg.eval_every and iteration % cfg.eval_every == 0:
                        row.update(evaluate(actor, eval_env, cfg.eval_episodes, eval_seed))
                    t_iter = time.perf_counter()
                    row["wall_s"] = rd.wall()
                    rd.log(row)
                    bar.advance(steps)
                    bar.set_postfix({k: f"{row[k]:.3g}" for k in (
                        "train_return", "train_success", "eval_success", "eval_sampled_success", "approx_kl",
                        "clip_fraction", "explained_variance", "loss_critic", "fps") if k in row})
                    if cfg.save_every and iteration % cfg.save_every == 0:
                        rd.save(iteration, actor, training_state())
                        # The next batch starts from freshly seeded envs, exactly as a run resumed from this
                        # checkpoint starts (the simulators' in-flight episodes are not in a checkpoint),
                        # so a resumed run repeats the uninterrupted one. GAE has already bootstrapped the
                        # cut episodes from V(next observation), as for a time limit.
                        if not multi:
                            env.set_seed(cfg.seed + iteration)
                            collector.reset()
                        elif cfg.collector == "multi_sync":  # the workers wait for the next batch request
                            collector.set_seed(cfg.seed + iteration)  # also resets
                    if env_steps >= cfg.total_env_steps:
                        break
        finally:
            collector.shutdown()
    final_eval = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
    rd.log({"iteration": iteration, "env_steps": env_steps, "final": True, "wall_s": rd.wall(), **final_eval})
    rd.history["final_eval"] = final_eval
    ckpt = rd.save(iteration, actor, training_state())
    plot_curve(rd.metrics_file, rd.path / "curve.png", x="env_steps",
               title="dmpo-finetune: held-out evaluation (eval: e = 0, no exploration; eval_sampled: as lerobot-eval)")
    eval_env.close()
    if env is not None and not env.is_closed:
        env.close()
    policy_dir = "policy" if cfg.algo == "gaussian" else "pretrained_model"
    summary.update({"final_eval": final_eval, "iteration": iteration, "env_steps": env_steps,
                    "eval_seeds": [eval_seed, eval_seed + cfg.eval_episodes - 1], "wall_s": rd.wall(),
                    "checkpoint": str(ckpt / policy_dir)})
    rd.write_summary(summary)
    return summary
