"""``dmpo-finetune``: PPO fine-tuning of a ``dmpo`` LeRobot checkpoint with TorchRL.

    dmpo-finetune --checkpoint=outputs/bc/checkpoints/last/pretrained_model --task=FetchReach-v4 \\
        --output_dir=outputs/ppo --total_env_steps=100000
    dmpo-finetune --algo=dppo --checkpoint=<a generator=diffusion checkpoint> --num_inference_steps=10 ...
    dmpo-finetune --algo=fpo --checkpoint=<a generator=flow_matching checkpoint> --num_inference_steps=10 ...

``--algo`` picks the actor and loss (the checkpoint must hold the matching generator; a mismatch is
refused with both names): ``dmpo`` (:class:`~torchrl_ext.actors.DMPOActor` +
:class:`~torchrl_ext.objectives.DMPOLoss`: clipped PPO + BC to the frozen BC policy + optional
dispersive term), ``dppo`` (:class:`~torchrl_ext.actors.DPPOActor` + :class:`~torchrl_ext.objectives.DPPOLoss`)
or ``fpo`` (:class:`~torchrl_ext.actors.FPOActor` + :class:`~torchrl_ext.objectives.FPOLoss`);
``gaussian`` is TorchRL's own PPO baseline from scratch (``ProbabilisticActor`` + ``TanhNormal`` MLP,
``ClipPPOLoss``, observations standardised from random-action steps, one action per env step; no
checkpoint in, its weights as ``policy/model.safetensors`` out: not a LeRobot policy).
Collector (TorchRL) -> GAE -> :func:`torchrl_ext.ppo.ppo_update` (separate Adam optimisers for actor
and critic, grad clipping, critic warm-up: the first ``critic_warmup_iters`` iterations train the
critic only, target-KL early stopping of the PPO epochs) -> periodic held-out evaluation.

Time is counted in *env steps*; one policy decision (a "macro step", what the collector counts)
executes ``n_action_steps`` env steps, and GAE discounts macro steps with
``gamma ** n_action_steps`` (rewards of a chunk are summed).

``--sim_backend=physx_cuda`` (ManiSkill tasks, a CUDA GPU, ``--collector=single``, ideally
``--device=cuda``): all ``--num_envs`` envs run in one ManiSkill GPU simulation in this process
(:class:`~torchrl_ext.maniskill_vec.ManiSkillVecEnv`, the same keys and transforms as the CPU envs);
the default ``cpu`` gives every env its own simulator.

``--collector`` chooses TorchRL's collector:

* ``single`` (default): one :class:`~torchrl.collectors.Collector` in this process over ``--num_envs``
  envs (``SerialEnv``, or ``ParallelEnv`` with ``--parallel=true``); the policy is the trained actor itself.
* ``multi_sync``: a :class:`~torchrl.collectors.MultiSyncCollector` with ``--collector_workers`` worker
  processes; ``--num_envs`` is the *total*, split evenly (each worker steps ``num_envs / collector_workers``
  envs of its own, so throughput comparisons keep the same envs). Every batch holds exactly the same number
  of decisions as with ``single`` (``frames_per_batch / collector_workers`` from each worker, concatenated to
  ``[num_envs, T]``), all collected with the weights of the last update.
* ``multi_async``: a :class:`~torchrl.collectors.MultiAsyncCollector`: each batch is one worker's
  ``frames_per_batch`` decisions (``[num_envs / collector_workers, T]``, i.e. ``collector_workers`` times longer
  rollouts than ``multi_sync``), and the workers keep collecting while this process trains. A batch can
  therefore have been collected by weights older than the last update, part of it even by the version before
  and part by the one after a push (``policy_lag`` in the metrics: updates pushed since the oldest
  weights in the batch). PPO stays correct with such data: its ratio ``pi_theta / pi_old`` uses the
  log-probabilities stored at collection time, i.e. of the policy that actually acted, so it is an
  importance weight with respect to the behaviour policy; the clipping then keeps the update close to that
  behaviour policy rather than to the current one, and a stale batch starts with ``approx_kl > 0`` (target-KL
  early stopping may cut it short). The budget counts the env steps of the batches trained on; TorchRL's
  workers may run and drop a rollout that found the output queue full (``torchrl/collectors/_runner.py``),
  and those steps are not counted.

Worker processes are started with ``--collector_start_method`` (``spawn``, TorchRL's default and the only
choice with CUDA: every worker imports torch / TorchRL / LeRobot anew, tens of seconds on a loaded machine;
``fork``: a second, Linux and CPU only). Each worker rebuilds the actor from the checkpoint
(:class:`ActorSpec`) and its envs with picklable factories (module-level functions + ``functools.partial``)
and receives the weights through an explicit ``SharedMemWeightSyncScheme(atomic=True)``: the weights are
copied to a shared-memory staging buffer after every PPO update (``collector.update_policy_weights_()``)
and each worker copies them into its private parameters under the lock its collector holds around every
policy call, so a policy call always sees one complete version (never a mix of two), and workers only
change weights when they are pushed. (The actor itself is not pickled to the workers: LeRobot's
normaliser keeps numpy views of its stats tensors, and moving those tensors to shared memory, as
TorchRL's spawn does for a policy it sends, leaves the views dangling in this process.)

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
``--total_env_steps``). With ``single`` and ``multi_sync`` a resumed run repeats the uninterrupted one:
after every checkpoint the envs are reseeded with ``seed + iteration`` and reset (``multi_sync``: the
collector's own ``set_seed``, which also seeds each worker's torch / numpy RNGs, the exploration noise), exactly
as a resumed run starts. ``multi_async`` cannot repeat it (which worker's batch comes next, and with which
weights, depends on timing), and its envs are only seeded at the start of a session: ``MultiAsyncCollector``'s
reset while workers are collecting discards or keeps in-flight batches depending on timing (and raises when
a batch waits in its output queue).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

__all__ = ["ALGOS", "COLLECTORS", "ActorSpec", "FinetuneConfig", "main", "make_multi_collector", "run",
           "worker_factories"]

ALGOS = ("dmpo", "dppo", "fpo", "gaussian")
COLLECTORS = ("single", "multi_sync", "multi_async")
SIM_BACKENDS = ("cpu", "physx_cuda")
START_METHODS = ("spawn", "fork", "forkserver")


@dataclass
class FinetuneConfig:
    """Options of ``dmpo-finetune`` (``--name=value`` on the command line)."""

    checkpoint: str = ""  # BC checkpoint: a pretrained_model/ folder or a Hub repo id
    algo: str = "dmpo"  # dmpo | dppo (diffusion checkpoints) | fpo (flow_matching checkpoints) | gaussian (no checkpoint)
    task: str = ""  # registry task (lerobot_dmpo.envs.tasks: PickCube-v1, FetchPickAndPlace-v4, ...) or "toy_reach"
    output_dir: str = "outputs/dmpo_finetune"
    resume: bool = False
    seed: int = 0
    device: str = "cpu"
    torch_threads: int = 1

    # environments
    num_envs: int = 16  # all envs together (with a multi collector: split evenly across the workers)
    parallel: bool = False  # ParallelEnv (processes) instead of SerialEnv (per worker with a multi collector)
    collector: str = "single"  # single | multi_sync | multi_async (TorchRL collector; see the module docstring)
    collector_workers: int = 2  # worker processes of a multi collector, each with num_envs / collector_workers envs
    sim_backend: str = "cpu"  # cpu (one simulator per env) | physx_cuda (ManiSkill tasks: all num_envs in one GPU simulation)
    collector_start_method: str = "spawn"  # spawn | fork (CPU only; starts the workers in ~1 s) | forkserver
    max_episode_steps: int | None = None  # default: the task's
    num_inference_steps: int | None = None  # sampler steps K (default: the checkpoint's)
    exploration_sigma_min: float | None = None  # dmpo: exploration std bounds (default: the checkpoint's)
    exploration_sigma_max: float | None = None
    ft_steps: int | None = None  # dmpo / dppo: fine-tune the last ft_steps chain steps (default: all)
    dppo_min_std: float = 0.1  # dppo: std of every denoising transition is max(its own std, this)
    fpo_num_draws: int = 8  # fpo: (tau, eps) draws per action for the CFM-loss ratio
    fpo_ratio_mode: str = "mean"  # fpo: mean | per_draw
    fpo_cfm_reduction: str = "sum"  # fpo: sum | mean of the CFM loss over a chunk's elements (see FPOLoss)
    gaussian_norm_steps: int = 1024  # gaussian: random-action steps for the observation normalisation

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
    bc_coeff: float = 0.1  # dmpo only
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
        if self.algo not in ALGOS:
            raise ValueError(f"--algo={self.algo!r} is unknown; choose one of {ALGOS}")
        for name in ("num_envs", "env_steps_per_batch", "num_epochs", "minibatch_size", "total_env_steps",
                     "eval_episodes", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")
        if self.sim_backend not in SIM_BACKENDS:
            raise ValueError(f"--sim_backend={self.sim_backend!r} is unknown; choose one of {SIM_BACKENDS}")
        if self.sim_backend == "physx_cuda" and self.collector != "single":
            raise ValueError("--sim_backend=physx_cuda simulates all --num_envs in this process on the GPU; use it "
                             f"with --collector=single (got --collector={self.collector})")
        if self.sim_backend == "physx_cuda" and self.algo == "gaussian":
            raise ValueError("--sim_backend=physx_cuda is for the checkpoint algorithms (dmpo, dppo, fpo), "
                             "not --algo=gaussian")
        from .objectives.fpo import CFM_REDUCTIONS, RATIO_MODES

        for name, choices in (("fpo_ratio_mode", RATIO_MODES), ("fpo_cfm_reduction", CFM_REDUCTIONS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"--{name}={getattr(self, name)!r} is unknown; choose one of {choices}")
        if self.collector not in COLLECTORS:
            raise ValueError(f"--collector={self.collector!r} is unknown; choose one of {COLLECTORS}")
        if self.collector_workers < 1:
            raise ValueError(f"--collector_workers must be >= 1, got {self.collector_workers}")
        if self.collector_start_method not in START_METHODS:
            raise ValueError(f"--collector_start_method={self.collector_start_method!r} is unknown; choose one of "
                             f"{START_METHODS}")
        if self.collector_start_method == "fork" and self.collector != "single" and self.device.startswith("cuda"):
            raise ValueError("--collector_start_method=fork cannot start collector workers of a CUDA process; "
                             "use spawn with --device=cuda")
        if self.collector != "single" and self.num_envs % self.collector_workers:
            raise ValueError(
                f"--num_envs={self.num_envs} is the total over the workers of --collector={self.collector} and "
                f"must be a multiple of --collector_workers={self.collector_workers}"
            )

    @property
    def envs_per_worker(self) -> int:
        """Envs each collector process steps (``num_envs`` with the single collector)."""
        return self.num_envs if self.collector == "single" else self.num_envs // self.collector_workers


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


# ----------------------------------------------------------------------------- actors and collectors
@dataclass(frozen=True)
class ActorSpec:
    """How to build the fine-tuned checkpoint actor (DMPO / DPPO / FPO) in any process: the checkpoint and
    every option that shapes the module or its sampling. Picklable and hashable, so collector worker
    processes rebuild the same module (same parameter tree) and then receive the live weights through the
    weight-sync scheme; the main process builds its actor with it too."""

    algo: str
    checkpoint: str
    device: str = "cpu"
    num_steps: int | None = None
    ft_steps: int | None = None
    dppo_min_std: float = 0.1
    fpo_num_draws: int = 8
    exploration_sigma_min: float | None = None
    exploration_sigma_max: float | None = None

    @classmethod
    def from_config(cls, cfg: FinetuneConfig, checkpoint: str) -> ActorSpec:
        return cls(algo=cfg.algo, checkpoint=str(checkpoint), device=cfg.device, num_steps=cfg.num_inference_steps,
                   ft_steps=cfg.ft_steps, dppo_min_std=cfg.dppo_min_std, fpo_num_draws=cfg.fpo_num_draws,
                   exploration_sigma_min=cfg.exploration_sigma_min, exploration_sigma_max=cfg.exploration_sigma_max)

    def build(self, *, init_from_ema: bool = True):
        from .actors import DMPOActor, DPPOActor, FPOActor

        common = {"device": self.device, "num_steps": self.num_steps, "init_from_ema": init_from_ema}
        if self.algo == "fpo":
            return FPOActor.from_pretrained(self.checkpoint, num_draws=self.fpo_num_draws, **common)
        if self.algo == "dppo":
            return DPPOActor.from_pretrained(self.checkpoint, min_std=self.dppo_min_std, ft_steps=self.ft_steps,
                                             **common)
        if self.algo != "dmpo":
            raise ValueError(f"ActorSpec builds checkpoint actors (dmpo, dppo, fpo), not algo={self.algo!r}")
        actor = DMPOActor.from_pretrained(self.checkpoint, ft_steps=self.ft_steps, **common)
        sigma = (self.exploration_sigma_min, self.exploration_sigma_max)
        if sigma != (None, None):
            lo = sigma[0] if sigma[0] is not None else actor.config.exploration_sigma_min
            hi = sigma[1] if sigma[1] is not None else actor.config.exploration_sigma_max
            actor.set_exploration_bounds(lo, hi)  # Python floats, not weights: every process must set them
        return actor


@functools.lru_cache(maxsize=4)
def _worker_actor(spec: ActorSpec):
    """The actor of a collector worker process, built once and shared by its policy and its envs (which
    need its processors); its weights are replaced by the sender's when the weight-sync scheme connects."""
    return spec.build(init_from_ema=False)


def _worker_policy(spec: ActorSpec):
    return _worker_actor(spec)


def _worker_env(spec: ActorSpec, task, num_envs: int, parallel: bool, max_episode_steps: int | None, device: str):
    from .envs import make_dmpo_env

    return make_dmpo_env(task, _worker_actor(spec), num_envs=num_envs, parallel=parallel,
                         max_episode_steps=max_episode_steps, device=device)


def worker_factories(spec: ActorSpec, task, *, num_envs: int, parallel: bool = False,
                     max_episode_steps: int | None = None, device: str = "cpu"):
    """Picklable zero-argument ``(create_env_fn, policy_factory)`` of a collector worker: ``num_envs`` envs
    of ``task`` (a task name or a picklable callable, see :func:`~torchrl_ext.envs.make_dmpo_env`) and the
    actor of ``spec``, built in the worker from the checkpoint (nothing of this process is pickled)."""
    return (functools.partial(_worker_env, spec, task, num_envs, parallel, max_episode_steps, device),
            functools.partial(_worker_policy, spec))


def _gaussian_worker_policy(obs_key: str, obs_dim: int, action_spec, num_envs: int):
    from .actors import make_gaussian_actor

    spec = action_spec.expand(num_envs, *action_spec.shape) if num_envs > 1 else action_spec
    return make_gaussian_actor(obs_key, obs_dim, spec)


def make_multi_collector(kind: str, policy, create_env_fn, policy_factory, *, num_workers: int,
                         frames_per_batch: int, envs_per_worker: int, device: str = "cpu", num_threads: int = 1,
                         track_policy_version: bool = True, start_method: str | None = "spawn"):
    """TorchRL multi-process collector for ``kind`` (``"multi_sync"`` or ``"multi_async"``).

    ``policy`` is this process's actor: TorchRL only reads its weights (it is not sent to the workers);
    each of the ``num_workers`` workers builds its own policy with ``policy_factory()`` and its envs
    (``envs_per_worker`` of them) with ``create_env_fn()``; both must be picklable. The weights go through
    ``SharedMemWeightSyncScheme(atomic=True)``: at start, and at every ``update_policy_weights_()``.

    ``frames_per_batch`` (decisions) is the size of every yielded batch: with ``multi_sync`` the sum over the
    workers (``frames_per_batch / num_workers`` each), with ``multi_async`` the batch of one worker. It must
    be a multiple of ``num_workers * envs_per_worker`` (sync) or of ``envs_per_worker`` (async), so that
    batches are exact. Batches are ``[envs, T]`` like the single collector's (sync: the workers' envs
    concatenated). With ``track_policy_version`` every frame carries ``"policy_version"``: the number of
    weight pushes the worker had applied when it acted.

    ``start_method`` starts the workers with ``spawn`` (TorchRL's default: each worker imports torch,
    TorchRL and LeRobot anew, tens of seconds on a loaded machine, and unpickles the factories), ``fork``
    (Linux, CPU only: the workers start in about a second from a copy of this process) or ``forkserver``;
    ``None`` uses the global one.
    """
    from torchrl.collectors import MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    step = num_workers * envs_per_worker if kind == "multi_sync" else envs_per_worker
    if frames_per_batch % step:
        raise ValueError(f"frames_per_batch={frames_per_batch} must be a multiple of {step} for {kind} "
                         f"({num_workers} workers x {envs_per_worker} envs)")
    common = dict(
        policy=policy, policy_factory=policy_factory, total_frames=-1, device=device,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        num_threads=num_threads, num_sub_threads=num_threads, track_policy_version=track_policy_version,
    )
    envs = [create_env_fn] * num_workers
    with _mp_start_method(start_method):  # the workers are started in the constructor
        if kind == "multi_sync":
            # Stack the workers' [n, T] (or [T]) batches to [W, n, T] and merge to [W * n, T]. (cat_results=0
            # would do it in one go but TorchRL refuses it without buffers, and the chunk action's spec is
            # dynamic (MultiAction: [-1, A]) so the workers collect without buffers: _multi_sync.py:419.)
            return MultiSyncCollector(envs, frames_per_batch=[frames_per_batch // num_workers] * num_workers,
                                      cat_results="stack", postproc=_merge_worker_dims if envs_per_worker > 1 else None,
                                      **common)
        if kind == "multi_async":
            return MultiAsyncCollector(envs, frames_per_batch=frames_per_batch, **common)
    raise ValueError(f"unknown multi collector {kind!r}; choose multi_sync or multi_async")


def _merge_worker_dims(data):
    return data.flatten(0, 1)


@contextlib.contextmanager
def _mp_start_method(method: str | None):
    """Make ``method`` the global multiprocessing start method meanwhile (TorchRL's multi collectors take
    theirs from it, ``torchrl/_utils.py:_get_default_mp_start_method``, and have no argument for it)."""
    import multiprocessing as mp

    previous = mp.get_start_method(allow_none=True)
    if method is None or method == previous:
        yield
        return
    mp.set_start_method(method, force=True)
    try:
        yield
    finally:
        mp.set_start_method(previous, force=True)


def _build_gaussian(cfg: FinetuneConfig, obs_norm):
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from .actors import make_gaussian_actor
    from .envs import make_gaussian_envs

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
        info["worker_policy_fn"] = functools.partial(_gaussian_worker_policy, obs_key, obs_dim,
                                                     eval_env.action_spec, n)
    return actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt, info


def _gpu_sim_factory(cfg: FinetuneConfig, actor):
    """``--sim_backend=physx_cuda``: a factory of :class:`~torchrl_ext.maniskill_vec.ManiSkillVecEnv` with
    ``cfg.num_envs`` sub-envs of the ManiSkill task (pixels when the policy has image inputs)."""
    from lerobot_dmpo.envs.tasks import get_task

    from .maniskill_vec import ManiSkillVecEnv

    if get_task(cfg.task).suite != "maniskill":
        raise ValueError(f"--sim_backend=physx_cuda needs a ManiSkill task; {cfg.task} is simulated on CPU only")
    images = actor.config.image_features
    size = next(iter(images.values())).shape[-1] if images else 64
    return functools.partial(ManiSkillVecEnv, cfg.task, cfg.num_envs, sim_backend="physx_cuda",
                             obs_type="pixels_agent_pos" if images else "state", image_size=int(size),
                             max_episode_steps=cfg.max_episode_steps, device=cfg.device)


def _build(cfg: FinetuneConfig, checkpoint: str | None, init_from_ema: bool, obs_norm=None):
    if cfg.algo == "gaussian":
        return _build_gaussian(cfg, obs_norm)
    from torchrl.objectives.value import GAE

    from .critics import make_dmpo_critic
    from .envs import make_dmpo_env
    from .objectives import BCSchedule, DMPOLoss, DPPOLoss, FPOLoss

    ppo_kwargs = {"clip_epsilon": cfg.clip_epsilon, "loss_critic_type": cfg.loss_critic_type,
                  "normalize_advantage": cfg.normalize_advantage, "critic_coeff": 1.0}
    spec = ActorSpec.from_config(cfg, checkpoint)
    actor = spec.build(init_from_ema=init_from_ema)
    critic = make_dmpo_critic(actor).to(cfg.device)
    extra: dict[str, Any] = {}
    if cfg.sim_backend == "physx_cuda":  # one ManiSkill GPU simulation of all the envs, batched in this process
        env = make_dmpo_env(_gpu_sim_factory(cfg, actor), actor, device=cfg.device)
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
    if cfg.algo == "fpo":
        loss = FPOLoss(actor, critic, ratio_mode=cfg.fpo_ratio_mode, cfm_reduction=cfg.fpo_cfm_reduction,
                       **ppo_kwargs)
    elif cfg.algo == "dppo":
        loss = DPPOLoss(actor, critic, entropy_coeff=cfg.entropy_coeff, **ppo_kwargs)
    else:
        schedule = BCSchedule(cfg.bc_schedule, initial=cfg.bc_coeff, final=cfg.bc_final,
                              num_steps=cfg.bc_decay_iters, rate=cfg.bc_rate)
        loss = DMPOLoss(actor, critic, bc_schedule=schedule, dispersive_coeff=cfg.dispersive_coeff,
                        entropy_coeff=cfg.entropy_coeff, **ppo_kwargs)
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
    from tqdm.auto import tqdm

    from lerobot_dmpo.envs.tasks import held_out_seed

    from .checkpoint import open_run_dir, save_training_checkpoint
    from .envs import executed_env_steps
    from .ppo import PPOUpdateConfig, check_finite, episode_stats, evaluate, ppo_update

    torch.set_num_threads(cfg.torch_threads)
    out_dir = Path(cfg.output_dir)
    if not cfg.resume:
        if cfg.algo == "gaussian" and cfg.checkpoint:
            raise ValueError("--algo=gaussian trains TorchRL's Gaussian policy from scratch; drop --checkpoint")
        if not cfg.checkpoint and cfg.algo != "gaussian":
            raise ValueError("--checkpoint is required (a dmpo pretrained_model/ folder or Hub id)")
        if not cfg.task:
            from lerobot_dmpo.envs.tasks import list_tasks

            raise ValueError(f"--task is required: one of {list_tasks()} or 'toy_reach' (no simulator)")
    last, state = open_run_dir(out_dir, resume=cfg.resume, what="fine-tuning")
    if state is not None:
        checkpoint = None if cfg.algo == "gaussian" else str(last / "pretrained_model")
    else:
        checkpoint = cfg.checkpoint
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)

    obs_norm = (state["obs_loc"], state["obs_scale"]) if state is not None and "obs_loc" in state else None
    actor, critic, env, eval_env, loss, gae, actor_opt, critic_opt, extra = _build(
        cfg, checkpoint, init_from_ema=state is None, obs_norm=obs_norm)
    iteration, env_steps, history = 0, int(extra.get("probe_steps", 0)), {}
    if state is not None:
        loss.load_state_dict(state["loss"])  # actor + critic weights, frozen reference, BC schedule
        actor_opt.load_state_dict(state["actor_opt"])
        critic_opt.load_state_dict(state["critic_opt"])
        iteration, env_steps = state["iteration"], state["env_steps"]
        history = state.get("history", {})
        torch.set_rng_state(state["torch_rng"])
    else:
        (out_dir / "finetune_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    n_exec = getattr(actor, "n_action_steps", 1)  # env steps per decision (1 for the Gaussian baseline)
    # decisions per batch: a multiple of the envs that collect one batch (all of them; one worker's for multi_async)
    batch_envs = cfg.envs_per_worker if cfg.collector == "multi_async" else cfg.num_envs
    frames_per_batch = max(batch_envs, (cfg.env_steps_per_batch // n_exec) // batch_envs * batch_envs)
    minibatch = min(cfg.minibatch_size, frames_per_batch)
    update_cfg = PPOUpdateConfig(num_epochs=cfg.num_epochs, minibatch_size=minibatch, target_kl=cfg.target_kl,
                                 max_grad_norm=cfg.max_grad_norm)
    remaining = cfg.total_env_steps - env_steps
    spec_env = env if env is not None else eval_env  # same transforms and keys
    finite_keys = [spec_env.reward_key, spec_env.action_key, *spec_env.observation_spec.keys(True, True)]
    multi = cfg.collector != "single"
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
            **({"obs_loc": extra["loc"], "obs_scale": extra["scale"]} if "loc" in extra else {}),
        }

    t_run, wall_before = time.perf_counter(), float(history.get("wall_s", 0.0))

    def wall() -> float:  # seconds of this run, evaluations included, summed over resumed sessions
        return wall_before + time.perf_counter() - t_run

    eval_seed = held_out_seed(cfg.seed)  # disjoint from the demonstrations' and the training envs' seeds
    if state is None:
        ev = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
        history["initial_eval"] = ev
        log({"iteration": 0, "env_steps": 0, "wall_s": 0.0, **ev})

    summary: dict[str, Any] = {"initial_eval": history.get("initial_eval")}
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
        bar = tqdm(total=cfg.total_env_steps, initial=env_steps, unit="step", disable=not cfg.progress,
                   dynamic_ncols=True, desc="dmpo-finetune")
        t_iter = time.perf_counter()
        try:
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
                    # the workers' tag at each env step (the root entry of a batch's first step is the tag of
                    # the step before it, so it can predate a push made between two batches)
                    row["policy_lag"] = pushes - int(data["next", "policy_version"].min())
                train_actor = iteration > cfg.critic_warmup_iters
                row.update(ppo_update(loss, data, buffer, actor_opt, critic_opt, update_cfg, train_actor=train_actor))
                if multi:
                    # the workers act with private copies: send them the new version (atomic: each worker
                    # swaps it in between two policy calls; this returns once every worker has it)
                    collector.update_policy_weights_()
                    pushes += 1
                if train_actor and hasattr(loss, "step_schedule"):
                    loss.step_schedule()
                if hasattr(loss, "bc_coeff"):
                    row["bc_coeff"] = float(loss.bc_coeff)
                now = time.perf_counter()
                row["fps"] = steps / max(now - t_iter, 1e-9)
                # where an iteration's time goes: the collector (env steps + acting), then GAE + the PPO epochs
                row["collect_s"], row["update_s"] = t_collected - t_iter, now - t_collected
                if cfg.eval_every and iteration % cfg.eval_every == 0:
                    row.update(evaluate(actor, eval_env, cfg.eval_episodes, eval_seed))
                t_iter = time.perf_counter()
                row["wall_s"] = history["wall_s"] = wall()
                log(row)
                bar.update(steps)
                bar.set_postfix({k: f"{row[k]:.3g}" for k in ("train_return", "train_success", "eval_success",
                                                            "eval_sampled_success",
                                                            "approx_kl", "clip_fraction", "explained_variance",
                                                            "loss_critic", "fps") if k in row})
                if cfg.save_every and iteration % cfg.save_every == 0:
                    save_training_checkpoint(out_dir, iteration, actor, training_state())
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
            bar.close()
            collector.shutdown()
    final_eval = evaluate(actor, eval_env, cfg.eval_episodes, eval_seed)
    log({"iteration": iteration, "env_steps": env_steps, "final": True, "wall_s": wall(), **final_eval})
    history["final_eval"] = final_eval
    ckpt = save_training_checkpoint(out_dir, iteration, actor, training_state())
    plot_curve(metrics_file, out_dir / "curve.png")
    eval_env.close()
    if env is not None and not env.is_closed:
        env.close()
    policy_dir = "policy" if cfg.algo == "gaussian" else "pretrained_model"
    summary.update({"final_eval": final_eval, "iteration": iteration, "env_steps": env_steps,
                    "checkpoint": str(ckpt / policy_dir)})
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


def parse_cli(config_cls, argv: list[str] | None, saved_name: str):
    """Parse ``config_cls`` from ``argv`` (default ``sys.argv``) with draccus. With ``--resume=true`` the
    options the run saved (``<output_dir>/<saved_name>``) are the defaults and the command line overrides them."""
    import draccus

    import lerobot_dmpo  # noqa: F401  (registers the dmpo policy type)

    args = list(sys.argv[1:] if argv is None else argv)
    config_path = None
    if _cli_value(args, "resume") in ("true", "True", "1"):
        saved = Path(_cli_value(args, "output_dir") or config_cls.output_dir) / saved_name
        if saved.is_file():
            config_path = str(saved)
    return draccus.parse(config_cls, config_path=config_path, args=args)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_cli(FinetuneConfig, argv, "finetune_config.json")
    summary = run(cfg)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
