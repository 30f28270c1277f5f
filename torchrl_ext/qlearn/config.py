"""Options of ``dmpo-qlearn`` (no torch at import: ``--help`` answers at once)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["FQL_ACTION_KEY", "FQL_OBS_KEY", "QL_ALGOS", "QLearnConfig"]

QL_ALGOS = ("mfq", "fql")
FQL_OBS_KEY, FQL_ACTION_KEY = "fql_observation", "fql_action"


@dataclass
class QLearnConfig:
    """Options of ``dmpo-qlearn`` (``--name=value`` on the command line)."""

    checkpoint: str = ""  # dmpo checkpoint (generator=meanflow): the actor (mfq) / the normalisation and chunking (fql)
    algo: str = "mfq"  # mfq (MeanFlowQLoss) | fql (TorchRL's FQLLoss, networks from scratch)
    dataset_root: str = ""  # LeRobotDataset folder with next.reward / next.done / next.success
    dataset_repo_id: str = ""  # default: local/<name of dataset_root>
    task: str = ""  # registry task of the online phase and of the evaluation
    output_dir: str = "outputs/dmpo_qlearn"  # run folder: checkpoints/, metrics.jsonl, curve.png, summary.json
    resume: bool = False  # continue the run in output_dir from checkpoints/last, with its saved options
    seed: int = 0  # torch seed; online envs use seeds 10,000 + seed + ..., evaluation 1,000,000 + seed + i
    device: str = "cpu"  # cpu | cuda | cuda:N
    torch_threads: int = 1  # torch intra-op threads
    reward: str = "sparse"  # online env reward: sparse (what dmpo-record --reward=sparse stores) | env

    # phases (gradient steps offline, env steps online)
    offline_steps: int = 10_000  # gradient steps on the dataset before the online phase
    online_env_steps: int = 0  # env steps of the online phase (0: offline only)
    num_envs: int = 4  # online envs collecting together
    env_steps_per_batch: int = 200  # env steps collected between two rounds of updates (online)
    updates_per_decision: float = 1.0  # gradient steps per collected decision (online update-to-data ratio)
    buffer_size: int = 1_000_000  # replay capacity in transitions (dataset + online)
    batch_size: int = 256  # transitions per gradient step

    # loss (mfq)
    num_candidates: int = 5  # K of the best-of-K targets and of acting
    num_critics: int = 2  # Q networks (targets aggregate them with q_aggregation)
    critic_hidden_dims: list[int] = field(default_factory=lambda: [256, 256])  # hidden widths of each critic MLP
    critic_layer_norm: bool = True  # LayerNorm in the critics (without it they diverged online; README)
    alpha_init: float = 1.0  # mfq: initial weight of the MeanFlow identity loss in the actor loss
    fixed_alpha: bool = False  # mfq: keep alpha at alpha_init instead of adapting it
    mfi_target_ratio: float = 1.5  # mfq: alpha adapts so L_MFI stays near this multiple of its value at BC
    q_aggregation: str = "min"  # min | mean over the target critics
    normalize_q_loss: bool = True  # the actor's -Q divided by its mean |Q| (the Q scale then does not set beta's)
    bc_weight: float = 10.0  # beta of ||a_theta(s, e) - a_ref(s, e)||^2 to the frozen starting policy (mfq; README)
    gamma: float = 0.99  # per env step (a decision of n_action_steps steps discounts gamma ** n_action_steps)
    tau: float = 0.005  # soft update of the target critics
    actor_lr: float = 1e-4  # mfq: Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the critics
    alpha_lr: float = 3e-4  # mfq: Adam learning rate of log(alpha)
    max_grad_norm: float = 10.0  # gradient-norm clip per parameter group
    critic_warmup_steps: int = 1000  # gradient steps that train the critics only (the actor starts at BC)

    # loss (fql)
    fql_alpha: float = 10.0  # distillation weight
    fql_lr: float = 3e-4  # Adam step of the flow and the student (the critics use critic_lr), as FQL's recipe
    fql_flow_steps: int = 10  # fql: Euler steps of the behaviour flow
    fql_hidden_dims: list[int] = field(default_factory=lambda: [256, 256, 256, 256])  # fql: hidden widths of the flow and student MLPs

    # evaluation and checkpoints (in gradient steps)
    eval_every: int = 2000  # gradient steps between held-out evaluations (0: only at start and end)
    eval_episodes: int = 20  # held-out episodes per evaluation
    eval_candidates: list[int] = field(default_factory=lambda: [1])  # also evaluate best-of-K with these K (mfq)
    eval_at_start: bool = True  # evaluate before the first gradient step (the starting policy)
    save_every: int = 5000  # gradient steps between checkpoints (the final state is always saved)
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        if self.algo not in QL_ALGOS:
            raise ValueError(f"--algo must be one of {list(QL_ALGOS)}, got {self.algo!r}")
        if self.reward not in ("sparse", "env"):
            raise ValueError(f"--reward must be 'sparse' or 'env', got {self.reward!r}")
        if self.q_aggregation not in ("min", "mean"):
            raise ValueError(f"--q_aggregation must be 'min' or 'mean', got {self.q_aggregation!r}")
        for name in ("num_envs", "env_steps_per_batch", "buffer_size", "batch_size", "num_candidates", "num_critics",
                     "fql_flow_steps", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        for name in ("offline_steps", "online_env_steps", "eval_every", "save_every", "critic_warmup_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"--{name} must be >= 0, got {getattr(self, name)}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "alpha_init", "mfi_target_ratio", "max_grad_norm",
                     "updates_per_decision", "fql_alpha", "fql_lr"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"--{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"--gamma must be in [0, 1] and --tau in (0, 1], got {self.gamma}, {self.tau}")
        if any(int(k) < 1 for k in self.eval_candidates):
            raise ValueError(f"--eval_candidates must be positive integers, got {self.eval_candidates}")

