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
(loss, optimiser, counters, RNG) + ``replay.safetensors`` (the buffer's transitions, offline and online; nothing runs when it is read), the
``checkpoints/last`` link (switched atomically), ``metrics.jsonl``, ``curve.png``, ``summary.json``.
``--resume=true`` continues from ``checkpoints/last`` with the saved options (command-line values
override them, e.g. a larger ``--online_env_steps``).
"""
from __future__ import annotations

from ..training.cli import cli_main, lazy_exports
from .config import QLearnConfig

__all__ = ["QLearnConfig", "load_transitions", "main", "make_fql_parts", "run"]

# torch, TorchRL and LeRobot load when a run starts, not for --help
__getattr__ = lazy_exports(__name__, {"run": "loop", "load_transitions": "data", "make_fql_parts": "fql"})


def main(argv: list[str] | None = None) -> int:
    """``dmpo-qlearn``: options -> ``run`` (``loop.py``) -> the summary as JSON (exit status 2 on a user's mistake)."""
    return cli_main("dmpo-qlearn", QLearnConfig, f"{__name__}.loop", argv, saved_name="qlearn_config.json")
