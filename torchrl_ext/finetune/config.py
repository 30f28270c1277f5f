"""Options of ``dmpo-finetune`` (no torch at import: ``--help`` answers at once)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ALGOS", "COLLECTORS", "SIM_BACKENDS", "START_METHODS", "FinetuneConfig"]

from ..algos import ALGORITHMS

ALGOS = tuple(ALGORITHMS)  # see torchrl_ext.algos
COLLECTORS = ("single", "multi_sync", "multi_async")
SIM_BACKENDS = ("cpu", "physx_cuda")
START_METHODS = ("spawn", "fork", "forkserver")


@dataclass
class FinetuneConfig:
    """Options of ``dmpo-finetune`` (``--name=value`` on the command line)."""

    checkpoint: str = ""  # BC checkpoint: a pretrained_model/ folder or a Hub repo id
    algo: str = "dmpo"  # dmpo | dppo (diffusion checkpoints) | fpo (flow_matching checkpoints) | gaussian (no checkpoint)
    task: str = ""  # registry task (lerobot_dmpo.envs.tasks: PickCube-v1, FetchPickAndPlace-v4, ...) or "toy_reach"
    output_dir: str = "outputs/dmpo_finetune"  # run folder: checkpoints/, metrics.jsonl, curve.png, summary.json
    resume: bool = False  # continue the run in output_dir from checkpoints/last, with its saved options
    seed: int = 0  # torch seed; training envs use seed + iteration, evaluation env seeds 1,000,000 + seed + i
    device: str = "cpu"  # cpu | cuda | cuda:N (actor, critic and updates)
    torch_threads: int = 1  # torch intra-op threads of this process (and of each collector worker)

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
    exploration_sigma_max: float | None = None  # dmpo: upper exploration std bound (default: the checkpoint's)
    ft_steps: int | None = None  # dmpo / dppo: fine-tune the last ft_steps chain steps (default: all)
    dppo_min_std: float = 0.1  # dppo: std of every denoising transition is max(its own std, this)
    fpo_num_draws: int = 8  # fpo: (tau, eps) draws per action for the CFM-loss ratio
    fpo_ratio_mode: str = "mean"  # fpo: mean | per_draw
    fpo_cfm_reduction: str = "sum"  # fpo: sum | mean of the CFM loss over a chunk's elements (see FPOLoss)
    gaussian_norm_steps: int = 1024  # gaussian: random-action steps for the observation normalisation

    # PPO
    total_env_steps: int = 100_000  # budget in env steps (a decision executes n_action_steps of them)
    env_steps_per_batch: int = 2048  # env steps collected per iteration (all envs together)
    num_epochs: int = 10  # PPO epochs over each collected batch
    minibatch_size: int = 256  # decisions (macro steps) per minibatch
    actor_lr: float = 5e-6  # small: one Adam step at 1e-4 already moves the KL far past the target
    critic_lr: float = 1e-3  # Adam learning rate of the critic
    gamma: float = 0.99  # per env step
    gae_lambda: float = 0.95  # GAE lambda (per decision)
    clip_epsilon: float = 0.2  # PPO ratio clip
    entropy_coeff: float = 0.0  # entropy bonus weight (0: off)
    loss_critic_type: str = "l2"  # l1 | l2 | smooth_l1 (TorchRL's ClipPPOLoss)
    normalize_advantage: bool = True  # standardise advantages per minibatch
    reward_scale: float = 1.0  # multiply rewards before GAE
    target_kl: float | None = 0.1  # stop the epochs once approx_kl > 1.5 * target_kl
    max_grad_norm: float = 1.0  # gradient-norm clip of actor and critic, each
    critic_warmup_iters: int = 3  # first iterations train the critic only

    # regularisers
    bc_schedule: str = "exponential"  # constant | linear | exponential
    bc_coeff: float = 0.1  # dmpo only
    bc_final: float = 0.0  # dmpo: BC weight the schedule decays to
    bc_decay_iters: int = 50  # linear: iterations to reach bc_final
    bc_rate: float = 0.95  # exponential: factor per iteration
    dispersive_coeff: float = 0.0  # dmpo: weight of the dispersive term on the actor's features (0: off)

    # evaluation / checkpoints
    eval_every: int = 5  # iterations (0: only at start and end)
    eval_episodes: int = 20  # held-out episodes per evaluation
    save_every: int = 10  # iterations (the final state is always saved)
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        from ..algos import get_algorithm

        get_algorithm(self.algo)  # an unknown name: the error lists the registered ones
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
        if self.algo == "fpo":  # the loss's own choices (loading torch for it only when FPO runs)
            from ..objectives.fpo import CFM_REDUCTIONS, RATIO_MODES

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
