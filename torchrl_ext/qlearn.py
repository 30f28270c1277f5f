"""``dmpo-qlearn``: MeanFlow Q-learning of a ``dmpo`` checkpoint, offline from a LeRobotDataset, then online.

    dmpo-record --task=FetchPickAndPlace-v4 --n_episodes=100 --quality_mix=expert=0.3,noisy=0.4,random=0.3 \\
        --reward=sparse --root=data/fetch_mixed
    lerobot-train --policy.type=dmpo --dataset.repo_id=local/fetch_mixed --dataset.root=data/fetch_mixed ...
    dmpo-qlearn --checkpoint=outputs/bc/checkpoints/last/pretrained_model --dataset_root=data/fetch_mixed \\
        --task=FetchPickAndPlace-v4 --offline_steps=20000 --online_env_steps=50000 --output_dir=outputs/mfq
    lerobot-eval --policy.path=outputs/mfq/checkpoints/last/pretrained_model ...   # acts best-of-K

``--algo=mfq`` (default): :class:`~torchrl_ext.objectives.MeanFlowQLoss` on the checkpoint's one-step
MeanFlow policy (actor loss ``-Q + alpha * L_MFI``, adaptive ``alpha``, best-of-K TD targets), acting
with :class:`~torchrl_ext.objectives.BestOfKActor`; its LeRobot checkpoints hold the critics
(``num_critics``) and ``num_action_candidates`` = K, so ``lerobot-eval`` acts best-of-K with them.
``--algo=fql``: TorchRL's own :class:`~torchrl.objectives.FQLLoss` (a flow-matching behaviour policy
with ``fql_flow_steps`` Euler steps, a one-step student distilled from it under the critics, MLPs
trained from scratch as FQL does) on the same transitions, env, budget and evaluation; the
checkpoint then only fixes the normalisation and the chunking (``n_obs_steps``, ``n_action_steps``) so
both methods see the same inputs, and the trained networks are saved as ``policy/model.safetensors``
(TorchRL modules, not a LeRobot policy).

Data flow (one loop for both algorithms)::

    LeRobotDataset (dmpo-record --reward=sparse)     -> load_transitions: macro-step transitions in the
                                                        TorchRL env's layout (normalised by the checkpoint's
                                                        preprocessor), into a TorchRL ReplayBuffer
    offline: offline_steps gradient steps on it       -> loss -> Adam (actor / critic / alpha groups), SoftUpdate
    online:  TorchRL Collector over make_dmpo_env(reward=sparse) with the acting policy; every batch of
             env_steps_per_batch env steps is added to the same buffer, then updates_per_decision x
             (decisions in the batch) gradient steps
    every eval_every gradient steps: held-out evaluation (env seeds 1,000,000 + seed + i, disjoint from
             the recording's seeds 0.. and the online envs' seeds); checkpoints/<step>/ + last

A transition is one policy decision (a *macro step*): observation (with its ``n_obs_steps`` history),
the executed rows ``action`` ``(n_action_steps, A)``, the whole chunk ``action_chunk`` ``(horizon, A)``
(the MeanFlow identity loss's target: the dataset's chunk, or online the chunk the policy chose), the
reward summed over the executed rows, the next observation, ``done`` and ``terminated`` (the tasks
terminate on success). A dataset transition whose rows run past the end of a failed (time-limited)
episode is dropped: the observation after the last recorded frame is not in the dataset.

Outputs under ``--output_dir``: ``checkpoints/<step>/{pretrained_model|policy}/`` + ``training_state.pt``
(loss, optimiser, counters, RNG) + ``replay.pt`` (the buffer's transitions, offline and online), the
``checkpoints/last`` link (switched atomically), ``metrics.jsonl``, ``curve.png``, ``summary.json``.
``--resume=true`` continues from ``checkpoints/last`` with the saved options (command-line values
override them, e.g. a larger ``--online_env_steps``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["QLearnConfig", "load_transitions", "main", "run"]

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
    output_dir: str = "outputs/dmpo_qlearn"
    resume: bool = False
    seed: int = 0
    device: str = "cpu"
    torch_threads: int = 1
    reward: str = "sparse"  # online env reward: sparse (what dmpo-record --reward=sparse stores) | env

    # phases (gradient steps offline, env steps online)
    offline_steps: int = 10_000
    online_env_steps: int = 0
    num_envs: int = 4
    env_steps_per_batch: int = 200  # env steps collected between two rounds of updates (online)
    updates_per_decision: float = 1.0  # gradient steps per collected decision (online update-to-data ratio)
    buffer_size: int = 1_000_000
    batch_size: int = 256

    # loss (mfq)
    num_candidates: int = 5  # K of the best-of-K targets and of acting
    num_critics: int = 2
    critic_hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    critic_layer_norm: bool = True  # LayerNorm in the critics (without it they diverged online; README)
    alpha_init: float = 1.0
    fixed_alpha: bool = False
    mfi_target_ratio: float = 1.5
    q_aggregation: str = "min"  # min | mean over the target critics
    normalize_q_loss: bool = True  # the actor's -Q divided by its mean |Q| (the Q scale then does not set beta's)
    bc_weight: float = 10.0  # beta of ||a_theta(s, e) - a_ref(s, e)||^2 to the frozen starting policy (mfq; README)
    gamma: float = 0.99  # per env step (a decision of n_action_steps steps discounts gamma ** n_action_steps)
    tau: float = 0.005  # soft update of the target critics
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    max_grad_norm: float = 10.0
    critic_warmup_steps: int = 1000  # gradient steps that train the critics only (the actor starts at BC)

    # loss (fql)
    fql_alpha: float = 10.0  # distillation weight
    fql_lr: float = 3e-4  # Adam step of the flow and the student (the critics use critic_lr), as FQL's recipe
    fql_flow_steps: int = 10
    fql_hidden_dims: list[int] = field(default_factory=lambda: [256, 256, 256, 256])

    # evaluation and checkpoints (in gradient steps)
    eval_every: int = 2000
    eval_episodes: int = 20
    eval_candidates: list[int] = field(default_factory=lambda: [1])  # also evaluate best-of-K with these K (mfq)
    eval_at_start: bool = True  # evaluate before the first gradient step (the starting policy)
    save_every: int = 5000
    progress: bool = True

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


# ----------------------------------------------------------------------------- data
def load_transitions(dataset_root: str | Path, actor, *, repo_id: str | None = None) -> TensorDict:
    """The macro-step transitions of a LeRobotDataset (see the module docstring), normalised with ``actor``'s
    preprocessor, in the layout of :func:`torchrl_ext.envs.make_dmpo_env` (observation keys with the history
    axis when ``n_obs_steps > 1``, ``action`` the executed rows, ``action_chunk`` the whole chunk).

    Raises a ``KeyError`` naming the missing column when the dataset lacks ``next.reward`` / ``next.done`` /
    ``next.success`` (record it with ``dmpo-record --reward=sparse``) or one of the policy's inputs."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(dataset_root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"--dataset_root={root} is not a LeRobotDataset (no meta/info.json); record one "
                                "with dmpo-record --reward=sparse")
    ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    cols = set(ds.hf_dataset.column_names)
    keys = list(actor._model_keys)
    need = [*keys, "action", "next.reward", "next.done", "episode_index", "frame_index"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise KeyError(f"the dataset {root} has no column(s) {missing} (it has {sorted(cols)}); Q-learning needs "
                       "the reward and done flags of every step: record with dmpo-record --reward=sparse")
    data = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(data["episode_index"]).reshape(-1)
    frame = np.asarray(data["frame_index"]).reshape(-1)
    order = np.lexsort((frame, ep))
    ep = ep[order]
    raw = {k: torch.as_tensor(np.asarray(data[k], dtype=np.float32)[order]) for k in [*keys, "action"]}
    reward = np.asarray(data["next.reward"], dtype=np.float32).reshape(-1)[order]
    done = np.asarray(data["next.done"]).reshape(-1).astype(bool)[order]
    success = (np.asarray(data["next.success"]).reshape(-1).astype(bool)[order] if "next.success" in cols
               else np.zeros_like(done))
    norm = actor.preprocessor(dict(raw))
    values = {k: torch.as_tensor(norm[k]).float().cpu() for k in [*keys, "action"]}

    cfg = actor.config
    n_obs, n_exec, horizon = cfg.n_obs_steps, cfg.n_action_steps, cfg.horizon
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    stops = np.r_[starts[1:], len(ep)]
    rows_t, rows_next, chunk_idx, exec_idx, rew, dn, term = [], [], [], [], [], [], []
    for a, b in zip(starts, stops, strict=True):
        length = b - a
        for t in range(length):
            m = min(n_exec, length - t)  # rows executed before the episode ends
            last = t + m - 1
            ended = t + m >= length
            terminated = bool(ended and success[a + last])
            if ended and not terminated:
                continue  # truncated (time limit, or the recording stopped): no observation after the last frame
            nxt = min(t + m, length - 1)
            rows_t.append([a + min(max(t - n_obs + 1 + i, 0), length - 1) for i in range(n_obs)])
            rows_next.append([a + min(max(nxt - n_obs + 1 + i, 0), length - 1) for i in range(n_obs)])
            chunk_idx.append([a + min(max(t - n_obs + 1 + i, 0), length - 1) for i in range(horizon)])
            exec_idx.append([a + min(t + i, length - 1) for i in range(n_exec)])
            rew.append(float(reward[a + t: a + t + m].sum()))
            dn.append(bool(ended))
            term.append(terminated)
    if not rows_t:
        raise ValueError(f"the dataset {root} yields no transitions (every episode too short or truncated)")
    idx_t, idx_n = torch.as_tensor(rows_t), torch.as_tensor(rows_next)
    n = len(rows_t)

    def obs(idx: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {}
        for td_key, k in zip(actor.observation_keys, keys, strict=True):
            x = values[k][idx]  # (N, n_obs, D)
            out[td_key] = x if n_obs > 1 else x[:, 0]
        return out

    return TensorDict({
        **obs(idx_t),
        actor.action_key: values["action"][torch.as_tensor(exec_idx)],
        "action_chunk": values["action"][torch.as_tensor(chunk_idx)],
        "next": {**obs(idx_n),
                 "reward": torch.as_tensor(rew, dtype=torch.float32).unsqueeze(-1),
                 "done": torch.as_tensor(dn).unsqueeze(-1),
                 "terminated": torch.as_tensor(term).unsqueeze(-1)},
    }, [n])


# ----------------------------------------------------------------------------- algorithms
class _Flatten(torch.nn.Module):
    """Observations (any history axis) -> one flat vector per sample (FQL's MLPs read one key)."""

    def __init__(self, n_obs_dims: list[int]):
        super().__init__()
        self.n_obs_dims = n_obs_dims

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        flat = [x.reshape(*x.shape[: x.ndim - nd], -1) for x, nd in zip(xs, self.n_obs_dims, strict=True)]
        return torch.cat(flat, -1)


class _Rows(torch.nn.Module):
    """FQL's flat action ``(n_action_steps * A,)`` -> the executed rows ``(n_action_steps, A)`` the env takes."""

    def __init__(self, n: int, a: int):
        super().__init__()
        self.n, self.a = n, a

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*x.shape[:-1], self.n, self.a)


def _fql_mlp(in_dim: int, out_dim: int, hidden: list[int], layer_norm: bool = False) -> torch.nn.Module:
    """FQL's MLP (TorchRL's ``MLP``, which concatenates several inputs): GELU (then LayerNorm, for the
    critics), Xavier-uniform weights, zero biases."""
    from torchrl.modules import MLP

    def activation():
        gelu = torch.nn.GELU(approximate="tanh")
        return torch.nn.Sequential(gelu, torch.nn.LayerNorm(hidden[0], eps=1e-6)) if layer_norm else gelu

    if layer_norm and len(set(hidden)) != 1:
        raise ValueError(f"FQL's critic layers share one width (LayerNorm after each); got {hidden}")
    net = MLP(in_features=in_dim, out_features=out_dim, num_cells=list(hidden), activation_class=activation)
    for m in net.modules():
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.xavier_uniform_(m.weight)
            torch.nn.init.zeros_(m.bias)
    return net


def _fql_parts(cfg: QLearnConfig, actor):
    """FQLLoss over flat observation / action keys, and its acting policy (student, flat -> rows)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import FlowMatchingPolicy, OneStepPolicy, ValueOperator
    from torchrl.objectives import FQLLoss

    c = actor.config
    obs_dim = sum(int(c.input_features[k].shape[0]) for k in actor._model_keys) * c.n_obs_steps
    act_dim = actor.n_action_steps * actor.action_dim
    flow = FlowMatchingPolicy(_fql_mlp(obs_dim + act_dim + 1, act_dim, cfg.fql_hidden_dims), act_dim,
                              cfg.fql_flow_steps, in_keys=[FQL_OBS_KEY], out_keys=[FQL_ACTION_KEY])
    student = OneStepPolicy(_fql_mlp(obs_dim + act_dim, act_dim, cfg.fql_hidden_dims), act_dim,
                            in_keys=[FQL_OBS_KEY], out_keys=[FQL_ACTION_KEY])
    critics = [ValueOperator(_fql_mlp(obs_dim + act_dim, 1, cfg.critic_hidden_dims, layer_norm=True),
                             in_keys=[FQL_OBS_KEY, FQL_ACTION_KEY], out_keys=["state_action_value"])
               for _ in range(cfg.num_critics)]
    loss = FQLLoss(flow, student, critics, num_qvalue_nets=cfg.num_critics, alpha=cfg.fql_alpha,
                   q_aggregation=cfg.q_aggregation, normalize_q_loss=cfg.normalize_q_loss)
    loss.set_keys(action=FQL_ACTION_KEY)
    n_dims = [1 if c.n_obs_steps == 1 else 2] * len(actor.observation_keys)
    flatten = TensorDictModule(_Flatten(n_dims), in_keys=list(actor.observation_keys), out_keys=[FQL_OBS_KEY])
    rows = TensorDictModule(_Rows(actor.n_action_steps, actor.action_dim), in_keys=[FQL_ACTION_KEY],
                            out_keys=[actor.action_key])
    acting = TensorDictSequential(flatten, student, rows)
    return loss, acting, flatten


def _add_fql_keys(td: TensorDictBase, flatten, actor) -> TensorDictBase:
    """Flat observation (now and next) and flat executed rows, the keys FQLLoss reads."""
    flatten(td)
    flatten(td.get("next"))
    a = td.get(actor.action_key)
    td.set(FQL_ACTION_KEY, a.reshape(*a.shape[:-2], -1))
    return td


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


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_policies(policies: dict[str, Any], env, num_episodes: int, seed: int) -> dict[str, float]:
    """``<name>_success`` / ``<name>_return`` of every acting policy over episodes on env seeds
    ``seed + i``; each episode's sampling noise comes from ``torch.manual_seed(seed + i)`` inside a forked
    RNG, so the training RNG stream does not depend on how often one evaluates."""
    out: dict[str, float] = {}
    for name, policy in policies.items():
        successes, returns = [], []
        for i in range(num_episodes):
            env.set_seed(seed + i)
            with torch.random.fork_rng():
                torch.manual_seed(seed + i)
                ro = env.rollout(100_000, policy, break_when_any_done=True)
            successes.append(bool(ro["next", "is_success"].any()))
            returns.append(float(ro["next", "reward"].sum()))
        out[f"{name}_success"] = sum(successes) / len(successes)
        out[f"{name}_return"] = sum(returns) / len(returns)
    return out


def plot_curve(metrics_file: Path, out_png: Path) -> None:
    """Held-out success against gradient steps, the start of the online phase marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    evals = [r for r in rows if "eval_success" in r]
    if not evals:
        return
    fig, ax = plt.subplots(figsize=(6, 3.4))
    names = sorted({k[: -len("_success")] for r in evals for k in r if k.startswith("eval") and k.endswith("_success")})
    for name in names:
        pts = [(r["grad_steps"], 100 * r[f"{name}_success"]) for r in evals if f"{name}_success" in r]
        ax.plot(*zip(*pts, strict=True), marker="o", label=name)
    online = [r["grad_steps"] for r in rows if r.get("phase") == "online"]
    if online:
        ax.axvline(min(online), color="grey", ls="--", lw=1, label="online phase starts")
    ax.set(xlabel="gradient steps", ylabel="held-out success (%)", ylim=(-2, 102))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("dmpo-qlearn: held-out evaluation", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- run
def _save(out_dir: Path, step: int, cfg: QLearnConfig, actor, loss, state: dict, buffer) -> Path:
    from .checkpoint import save_training_checkpoint
    from .objectives import export_critics

    if cfg.algo == "mfq":
        export_critics(loss, num_candidates=cfg.num_candidates)
        ckpt = save_training_checkpoint(out_dir, step, actor, state)
    else:
        ckpt = save_training_checkpoint(out_dir, step, _FQLWeights(loss), state)
    torch.save(buffer.storage._storage[: len(buffer)].clone(), ckpt / "replay.pt")  # noqa: SLF001
    return ckpt


class _FQLWeights(torch.nn.Module):
    """What an FQL checkpoint stores (``policy/model.safetensors``): the loss's flow, student and critics."""

    def __init__(self, loss):
        super().__init__()
        self.__dict__["loss"] = loss

    def state_dict(self, *args, **kwargs):
        return {k: v.detach().contiguous() for k, v in self.__dict__["loss"].state_dict().items()
                if isinstance(v, torch.Tensor)}


def run(cfg: QLearnConfig) -> dict[str, Any]:
    """Train offline then online; returns a summary (evaluations, counts, checkpoint path)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SoftUpdate
    from tqdm.auto import tqdm

    from lerobot_dmpo.envs.tasks import held_out_seed

    from .actors import DMPOActor
    from .checkpoint import open_run_dir
    from .envs import executed_env_steps, make_dmpo_env
    from .objectives import BestOfKActor, MeanFlowQLoss, import_critics, make_dmpo_qvalue

    torch.set_num_threads(cfg.torch_threads)
    out_dir = Path(cfg.output_dir)
    if not cfg.resume:
        if not cfg.checkpoint:
            raise ValueError("--checkpoint is required (a dmpo pretrained_model/ folder or Hub id)")
        if not cfg.dataset_root:
            raise ValueError("--dataset_root is required (a LeRobotDataset recorded with dmpo-record --reward=sparse)")
        if not cfg.task:
            raise ValueError("--task is required (the env of the online phase and of the evaluation)")
    last, state = open_run_dir(out_dir, resume=cfg.resume, what="dmpo-qlearn")
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)

    # the mfq actor continues from the last checkpoint on resume (its weights are also in the loss state)
    source = str(last / "pretrained_model") if (state is not None and cfg.algo == "mfq") else cfg.checkpoint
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
        loss, acting, flatten = _fql_parts(cfg, actor)
        loss.make_value_estimator(gamma=cfg.gamma ** n_exec)
        eval_policies = {"eval": acting}
    updater = SoftUpdate(loss, tau=cfg.tau)
    optim = torch.optim.Adam(_param_groups(cfg, loss))

    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    grad_steps, env_steps, history = 0, 0, {}
    if state is not None:
        loss.load_state_dict(state["loss"])
        optim.load_state_dict(state["optim"])
        grad_steps, env_steps, history = state["grad_steps"], state["env_steps"], state.get("history", {})
        buffer.extend(torch.load(last / "replay.pt", weights_only=False))
        torch.set_rng_state(state["torch_rng"])
    else:
        data = load_transitions(cfg.dataset_root, actor, repo_id=cfg.dataset_repo_id or None)
        if cfg.algo == "fql":
            data = data.exclude("action_chunk")  # FQL's losses do not read the chunk (its student acts rows only)
        if len(data) > cfg.buffer_size:
            raise ValueError(f"the dataset has {len(data)} transitions but --buffer_size={cfg.buffer_size}")
        buffer.extend(data)
        history["dataset_transitions"] = len(data)
        (out_dir / "qlearn_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    keys = list(buffer[:1].keys(True, True))  # what every transition holds (online batches are cut to it)

    eval_env = make_dmpo_env(cfg.task, actor, num_envs=1, reward=cfg.reward, device=cfg.device)
    eval_seed = held_out_seed(cfg.seed)
    metrics_file = out_dir / "metrics.jsonl"
    if state is not None and metrics_file.is_file():
        kept = [ln for ln in metrics_file.read_text().splitlines() if ln.strip() and
                json.loads(ln).get("grad_steps", 0) <= grad_steps and not json.loads(ln).get("final")]
        metrics_file.write_text("".join(ln + "\n" for ln in kept))

    def log(row: dict[str, Any]) -> None:
        with open(metrics_file, "a") as f:
            f.write(json.dumps(row) + "\n")

    def training_state() -> dict[str, Any]:
        return {"loss": loss.state_dict(), "optim": optim.state_dict(), "grad_steps": grad_steps,
                "env_steps": env_steps, "history": history, "torch_rng": torch.get_rng_state(),
                "config": dataclasses.asdict(cfg)}

    t0, wall_before = time.perf_counter(), float(history.get("wall_s", 0.0))

    def wall() -> float:
        return wall_before + time.perf_counter() - t0

    def evaluate() -> dict[str, float]:
        loss.eval()
        try:
            return evaluate_policies(eval_policies, eval_env, cfg.eval_episodes, eval_seed)
        finally:
            loss.train()

    if state is None and cfg.eval_at_start:
        ev = evaluate()
        history["initial_eval"] = ev
        log({"grad_steps": 0, "env_steps": 0, "phase": "offline", "wall_s": 0.0, **ev})

    def update() -> dict[str, float]:
        nonlocal grad_steps
        batch = buffer.sample().to(cfg.device)
        if flatten is not None:
            _add_fql_keys(batch, flatten, actor)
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
            row.update(evaluate())
        row["wall_s"] = history["wall_s"] = wall()
        log(row)
        if cfg.save_every and grad_steps % cfg.save_every == 0:
            _save(out_dir, grad_steps, cfg, actor, loss, training_state(), buffer)

    total_bar = cfg.offline_steps + int(cfg.online_env_steps * cfg.updates_per_decision / n_exec)
    bar = tqdm(total=total_bar, initial=min(grad_steps, total_bar), unit="update", disable=not cfg.progress,
               dynamic_ncols=True, desc=f"dmpo-qlearn {cfg.algo}")
    try:
        # offline
        while grad_steps < cfg.offline_steps:
            row = {"phase": "offline", **update()}
            row.update(grad_steps=grad_steps, env_steps=env_steps)
            checkpoint_and_eval(row)
            bar.update(1)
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
                        bar.update(1)
                    bar.set_postfix({"env_steps": env_steps, **{k: f"{row[k]:.3g}" for k in
                                                                ("loss_qvalue", "alpha", "eval_success") if k in row}})
                    if env_steps >= cfg.online_env_steps:
                        break
            finally:
                collector.shutdown()
                if not env.is_closed:
                    env.close()
    finally:
        bar.close()
    final_eval = evaluate()
    history["final_eval"] = final_eval
    log({"grad_steps": grad_steps, "env_steps": env_steps, "final": True, "wall_s": wall(), **final_eval})
    ckpt = _save(out_dir, grad_steps, cfg, actor, loss, training_state(), buffer)
    plot_curve(metrics_file, out_dir / "curve.png")
    eval_env.close()
    policy_dir = "pretrained_model" if cfg.algo == "mfq" else "policy"
    summary = {"initial_eval": history.get("initial_eval"), "final_eval": final_eval, "grad_steps": grad_steps,
               "env_steps": env_steps, "dataset_transitions": history.get("dataset_transitions"),
               "eval_seeds": [eval_seed, eval_seed + cfg.eval_episodes - 1], "wall_s": wall(),
               "checkpoint": str(ckpt / policy_dir)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> None:
    from .finetune import parse_cli

    cfg = parse_cli(QLearnConfig, argv, "qlearn_config.json")
    print(json.dumps(run(cfg), indent=2))


if __name__ == "__main__":
    main()
