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
``--total_env_steps``), and the merged options are written back, so a later plain ``--resume=true`` keeps
them (every spelling of a boolean draccus accepts works: ``--resume=true``, ``yes``, ``on``, ...). A new run
in a folder whose earlier run stopped before its first checkpoint first removes that run's metrics (and
says so). With ``single`` and ``multi_sync`` a resumed run repeats the uninterrupted one:
after every checkpoint the envs are reseeded with ``seed + iteration`` and reset (``multi_sync``: the
collector's own ``set_seed``, which also seeds each worker's torch / numpy RNGs, the exploration noise), exactly
as a resumed run starts. ``multi_async`` cannot repeat it (which worker's batch comes next, and with which
weights, depends on timing), and its envs are only seeded at the start of a session: ``MultiAsyncCollector``'s
reset while workers are collecting discards or keeps in-flight batches depending on timing (and raises when
a batch waits in its output queue).
"""
from __future__ import annotations

from ..training.cli import cli_main, lazy_exports
from .config import ALGOS, COLLECTORS, FinetuneConfig

__all__ = ["ALGOS", "COLLECTORS", "ActorSpec", "FinetuneConfig", "main", "make_multi_collector", "run",
           "worker_factories"]

# torch, TorchRL and LeRobot load when a run starts, not for --help
__getattr__ = lazy_exports(__name__, {"run": "loop", "gpu_sim_factory": "loop", "ActorSpec": "collectors",
                                      "make_multi_collector": "collectors", "worker_factories": "collectors"})


def main(argv: list[str] | None = None) -> int:
    """``dmpo-finetune``: options -> ``run`` (``loop.py``) -> the summary as JSON (exit status 2 on a user's mistake)."""
    return cli_main("dmpo-finetune", FinetuneConfig, f"{__name__}.loop", argv, saved_name="finetune_config.json")
