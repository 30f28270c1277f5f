"""TorchRL collectors of ``dmpo-finetune``: the picklable actor recipe (:class:`ActorSpec`), the worker
factories, and the multi-process collectors (see the package docstring)."""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

from .config import FinetuneConfig

__all__ = ["ActorSpec", "make_multi_collector", "worker_factories"]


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
        from ..algos import get_algorithm

        algo = get_algorithm(self.algo)
        if algo.build_actor is None:
            raise ValueError(f"ActorSpec builds checkpoint actors, not algo={self.algo!r} (it has no checkpoint)")
        return algo.build_actor(self, device=self.device, num_steps=self.num_steps, init_from_ema=init_from_ema)


@functools.lru_cache(maxsize=4)
def _worker_actor(spec: ActorSpec):
    """The actor of a collector worker process, built once and shared by its policy and its envs (which
    need its processors); its weights are replaced by the sender's when the weight-sync scheme connects."""
    return spec.build(init_from_ema=False)


def _worker_policy(spec: ActorSpec):
    return _worker_actor(spec)


def _worker_env(spec: ActorSpec, task, num_envs: int, parallel: bool, max_episode_steps: int | None, device: str):
    from ..envs import make_dmpo_env

    return make_dmpo_env(task, _worker_actor(spec), num_envs=num_envs, parallel=parallel,
                         max_episode_steps=max_episode_steps, device=device)


def worker_factories(spec: ActorSpec, task, *, num_envs: int, parallel: bool = False,
                     max_episode_steps: int | None = None, device: str = "cpu"):
    """Picklable zero-argument ``(create_env_fn, policy_factory)`` of a collector worker: ``num_envs`` envs
    of ``task`` (a task name or a picklable callable, see :func:`~torchrl_ext.envs.make_dmpo_env`) and the
    actor of ``spec``, built in the worker from the checkpoint (nothing of this process is pickled)."""
    return (functools.partial(_worker_env, spec, task, num_envs, parallel, max_episode_steps, device),
            functools.partial(_worker_policy, spec))


def gaussian_worker_policy(obs_key: str, obs_dim: int, action_spec, num_envs: int):
    from ..actors import make_gaussian_actor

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

