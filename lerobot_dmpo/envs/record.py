"""Record scripted-expert demonstrations of a registered task into a LeRobotDataset v3 (``dmpo-record``).

Each episode ``i`` resets the task env with seed ``seed + i`` and the expert with
``np.random.default_rng([seed, i])`` (which also draws the strategy unless one is forced), so
re-running with the same arguments writes the same data.

Dataset layout (keys match what :mod:`lerobot_dmpo.envs.configs` feeds a policy in ``lerobot-eval``):

=============================  ==========  ==================  ===========================================
feature                        dtype       shape               content
=============================  ==========  ==================  ===========================================
``observation.state``          float32     ``(state_dim,)``    env ``agent_pos`` *before* the action
``observation.images.<cam>``   image       ``(S, S, 3)``       env ``pixels[cam]`` (``obs_type="pixels_agent_pos"``)
``action``                     float32     ``(action_dim,)``   expert action in ``[-1, 1]``
``next.reward``                float32     ``(1,)``            reward of the step
``next.done``                  bool        ``(1,)``            terminated or truncated after the step
``next.success``               bool        ``(1,)``            ``info["is_success"]`` after the step
``episode_strategy``           int64       ``(1,)``            index into the expert's ``strategies``
``episode_quality``            int64       ``(1,)``            index into ``QUALITIES`` (only with ``quality_mix``)
``task`` (per frame)           string                          ``TaskSpec.description``
=============================  ==========  ==================  ===========================================

Mixed-quality data (``quality_mix``, for offline RL): each attempted episode is played by one of
``QUALITIES``: ``expert`` (the scripted expert), ``noisy`` (the expert's action plus Gaussian noise of
std ``noise_std``, clipped to ``[-1, 1]``) or ``random`` (uniform actions in ``[-1, 1]``, which almost
always fail). The fractions are exact: ``round(fraction * n_episodes)`` episodes of each kind (the
remainder to the largest), in an order shuffled with ``default_rng([seed, 1])``; the noise of episode
``i`` comes from ``default_rng([seed, i, 1])``. ``reward="sparse"`` stores ``next.reward`` = 1.0 on the
step that succeeds and 0.0 otherwise (the task envs end an episode on success), instead of the env's
own reward. Success is recorded per episode and per kind in ``meta/dmpo_record.json``.

Cameras are stored as ``"image"`` (PNG inside the parquet files) by default: for the small images
used here that decodes faster on CPU than seeking in MP4 videos; ``use_videos=True`` / ``--video``
stores MP4 instead. ``meta/dmpo_record.json`` records the arguments, the strategy names, and per
episode the env seed, strategy, length, success and whether it was kept.

Safety: ``root`` must not exist (never overwritten). Recording goes to a hidden sibling directory
``.<name>.recording-<id>/dataset`` that is renamed to ``root`` only after ``finalize()`` succeeded, so an
interrupted or failed run leaves nothing at ``root`` that could load as a truncated dataset. An exception,
Ctrl-C (exit status 130) or, in ``dmpo-record``, SIGTERM / SIGHUP (143 / 129) removes the hidden directory.
After ``kill -9`` (nothing can run) it stays; its ``dmpo_record_owner.json`` (pid, process start time, host,
boot id) lets the next recording into the same parent directory tell it from a live one: it removes the
folders of recordings whose process is gone, leaves live ones alone, and names in one line those whose
owner it cannot check (another host or container, before a restart, an earlier version).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
import uuid
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .tasks import OBS_TYPES, TaskSpec, get_task, list_tasks

SIDECAR_NAME = "dmpo_record.json"  # under <root>/meta/
OWNER_NAME = "dmpo_record_owner.json"  # in the hidden work folder of a recording: its process
QUALITIES = ("expert", "noisy", "random")  # who plays an episode of a mixed-quality dataset
REWARDS = ("env", "sparse")


@dataclass
class EpisodeRecord:
    """One attempted expert episode."""

    attempt: int  # i: env seed = seed + i, expert rng = default_rng([seed, i])
    env_seed: int
    strategy: str
    success: bool
    length: int
    kept: bool
    episode_index: int | None  # index in the dataset (None when dropped by only_success)
    quality: str = "expert"  # one of QUALITIES


def parse_quality_mix(text: str, n_episodes: int) -> dict[str, int]:
    """``"expert=0.5,noisy=0.3,random=0.2"`` -> episodes per kind, summing to ``n_episodes``.

    Raises ``ValueError`` naming ``quality_mix`` for an unknown kind, a bad number, a negative
    fraction, or fractions that do not sum to 1."""
    fractions: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, eq, value = part.partition("=")
        name = name.strip()
        if name not in QUALITIES or not eq:
            raise ValueError(f"quality_mix: {part!r} is not <kind>=<fraction> with kind one of {list(QUALITIES)}")
        try:
            fractions[name] = float(value)
        except ValueError:
            raise ValueError(f"quality_mix: {value!r} (for {name}) is not a number") from None
        if not 0.0 <= fractions[name] <= 1.0:
            raise ValueError(f"quality_mix: the fraction of {name} must be in [0, 1], got {fractions[name]}")
    if not fractions or abs(sum(fractions.values()) - 1.0) > 1e-6:
        raise ValueError(f"quality_mix: the fractions must sum to 1, got {text!r} (sum {sum(fractions.values()):g})")
    counts = {k: int(round(f * n_episodes)) for k, f in fractions.items()}
    largest = max(fractions, key=fractions.get)
    counts[largest] += n_episodes - sum(counts.values())
    if counts[largest] < 0:
        raise ValueError(f"quality_mix: {text!r} cannot be split over {n_episodes} episodes")
    return {k: counts.get(k, 0) for k in QUALITIES}


def episode_qualities(counts: dict[str, int], seed: int) -> list[str]:
    """The kind of every attempted episode: the counts of :func:`parse_quality_mix`, shuffled with
    ``default_rng([seed, 1])``."""
    kinds = [k for k in QUALITIES for _ in range(counts[k])]
    order = np.random.default_rng([seed, 1]).permutation(len(kinds))
    return [kinds[j] for j in order]


@dataclass
class RecordReport:
    """What :func:`record_dataset` wrote, and how well the expert did."""

    task: str
    root: Path
    repo_id: str
    n_episodes: int  # attempted
    n_kept: int
    n_frames: int  # frames in the dataset (kept episodes)
    success_rate: float  # expert success rate over all attempted episodes
    success_rate_per_strategy: dict[str, float | None]  # None: strategy never drawn
    episodes_per_strategy: dict[str, int]
    seconds: float  # wall-clock, env creation and finalize included
    frames_per_second: float  # env steps (kept or not) per second of the episode loop (sim + expert + writing)
    episodes: list[EpisodeRecord] = field(default_factory=list)
    success_rate_per_quality: dict[str, float] | None = None  # mixed-quality data only

    def summary(self) -> str:
        per = ", ".join(
            f"{s}: {rate:.0%} of {self.episodes_per_strategy[s]}" if rate is not None else f"{s}: - of 0"
            for s, rate in self.success_rate_per_strategy.items()
        )
        if self.success_rate_per_quality:
            counts = Counter(e.quality for e in self.episodes)
            per += "; by quality: " + ", ".join(f"{q} {rate:.0%} of {counts[q]}"
                                                for q, rate in self.success_rate_per_quality.items())
        who = "success" if self.success_rate_per_quality else "expert success"
        return (
            f"{self.task}: {who} {self.success_rate:.1%} over {self.n_episodes} episodes ({per}); "
            f"kept {self.n_kept} episodes / {self.n_frames} frames in {self.root} "
            f"({self.seconds:.1f} s, {self.frames_per_second:.0f} frames/s)"
        )


def dataset_features(spec: TaskSpec, obs_type: str = "state", image_size: int = 64, use_videos: bool = False,
                     mixed_quality: bool = False) -> dict:
    """LeRobotDataset ``features`` written by :func:`record_dataset` for ``spec``."""
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (spec.state_dim,), "names": None},
    }
    if obs_type == "pixels_agent_pos":
        for cam in spec.cameras:
            feats[f"observation.images.{cam}"] = {
                "dtype": "video" if use_videos else "image",
                "shape": (image_size, image_size, 3),
                "names": ["height", "width", "channel"],
            }
    feats["action"] = {"dtype": "float32", "shape": (spec.action_dim,), "names": None}
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["episode_strategy"] = {"dtype": "int64", "shape": (1,), "names": None}
    if mixed_quality:
        feats["episode_quality"] = {"dtype": "int64", "shape": (1,), "names": None}
    return feats


def _check_args(spec: TaskSpec, obs_type: str, image_size: int, n_episodes: int, strategy: str | None,
                strategies: tuple[str, ...]) -> None:
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type {obs_type!r} is unknown; choose one of {list(OBS_TYPES)}")
    if obs_type == "pixels_agent_pos" and not spec.cameras:
        raise ValueError(f"task {spec.name} has no cameras; use obs_type='state'")
    if int(image_size) <= 0:
        raise ValueError(f"image_size must be a positive integer, got {image_size}")
    if int(n_episodes) < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if strategy is not None and strategy not in strategies:
        raise ValueError(f"strategy {strategy!r} is unknown for {spec.name}; choose one of {list(strategies)}")


def _frame(obs: dict[str, Any], action: np.ndarray, reward: float, done: bool, success: bool,
           strategy_index: int, cameras: tuple[str, ...], task: str, quality_index: int | None = None) -> dict[str, Any]:
    frame: dict[str, Any] = {"observation.state": np.asarray(obs["agent_pos"], dtype=np.float32)}
    for cam in cameras:
        frame[f"observation.images.{cam}"] = np.asarray(obs["pixels"][cam], dtype=np.uint8)
    frame["action"] = np.asarray(action, dtype=np.float32)
    frame["next.reward"] = np.array([reward], dtype=np.float32)
    frame["next.done"] = np.array([done], dtype=bool)
    frame["next.success"] = np.array([success], dtype=bool)
    frame["episode_strategy"] = np.array([strategy_index], dtype=np.int64)
    if quality_index is not None:
        frame["episode_quality"] = np.array([quality_index], dtype=np.int64)
    frame["task"] = task
    return frame


def record_dataset(
    task: str,
    root: str | os.PathLike,
    n_episodes: int,
    *,
    seed: int = 0,
    obs_type: str = "state",
    image_size: int = 64,
    only_success: bool = False,
    repo_id: str | None = None,
    use_videos: bool = False,
    strategy: str | None = None,
    max_episode_steps: int | None = None,
    progress: bool = True,
    quality_mix: str | None = None,
    noise_std: float = 0.3,
    reward: str = "env",
) -> RecordReport:
    """Roll out ``task``'s scripted expert ``n_episodes`` times and write a LeRobotDataset at ``root``.

    Args:
        task: registered task name (see :func:`~lerobot_dmpo.envs.tasks.list_tasks`).
        root: dataset directory; must not exist yet.
        n_episodes: episodes to *attempt* (with ``only_success`` fewer may be kept).
        seed: episode ``i`` uses env seed ``seed + i`` and expert rng ``default_rng([seed, i])``.
        obs_type: ``"state"`` or ``"pixels_agent_pos"`` (adds every camera of the task).
        image_size: side of the square camera images.
        only_success: drop episodes in which the expert failed.
        repo_id: dataset id stored in the metadata (default ``local/<root name>``); load the
            dataset with ``LeRobotDataset(repo_id, root=root)``.
        use_videos: store cameras as MP4 videos instead of PNG images.
        strategy: force one expert strategy (default: drawn uniformly per episode).
        max_episode_steps: episode time limit (default: the task's).
        progress: show a tqdm progress bar and print the summary.
        quality_mix: mixed-quality data, e.g. ``"expert=0.5,noisy=0.3,random=0.2"`` (module docstring).
        noise_std: std of the action noise of ``noisy`` episodes.
        reward: ``"env"`` (the env's reward) or ``"sparse"`` (1.0 on the successful step, else 0.0).

    Returns:
        A :class:`RecordReport` (expert success rate overall and per strategy, episodes kept, ...).

    Raises:
        ValueError: unknown task / strategy / obs_type, or ``only_success`` kept no episode.
        FileExistsError: ``root`` exists.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: PLC0415  (heavy import)
    from tqdm.auto import tqdm  # noqa: PLC0415

    spec = get_task(task)
    expert = spec.make_expert()
    _check_args(spec, obs_type, image_size, n_episodes, strategy, tuple(expert.strategies))
    if reward not in REWARDS:
        raise ValueError(f"reward {reward!r} is unknown; choose one of {list(REWARDS)}")
    if not noise_std >= 0.0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    if quality_mix and only_success:
        raise ValueError("quality_mix records failed episodes on purpose; it cannot be combined with only_success")
    qualities = episode_qualities(parse_quality_mix(quality_mix, n_episodes), seed) if quality_mix else None
    root = Path(root).expanduser().absolute()
    if root.exists():
        raise FileExistsError(
            f"dataset root {root} already exists; dmpo-record never overwrites a dataset: "
            "pick a new --root or delete the existing directory first"
        )
    repo_id = repo_id or f"local/{root.name}"
    cameras = spec.cameras if obs_type == "pixels_agent_pos" else ()
    strategies = tuple(expert.strategies)

    root.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale_recordings(root.parent)
    work_dir: Path | None = None  # .<name>.recording-<id>/: the owner file, and the dataset being written
    env = None
    dataset = None
    episodes: list[EpisodeRecord] = []
    hf_bars_were_on = _hf_progress_bars(False)  # HF `datasets` prints a "Map" bar per saved episode
    start = time.perf_counter()
    total_steps = 0
    try:
        work_dir = _claim_work_dir(root)
        tmp_root = work_dir / "dataset"
        env = spec.make_env(obs_type=obs_type, image_size=image_size, render_mode=None,
                            max_episode_steps=max_episode_steps)
        horizon = int(env._max_episode_steps)
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=spec.fps,
            features=dataset_features(spec, obs_type, image_size, use_videos, mixed_quality=qualities is not None),
            root=tmp_root,
            use_videos=use_videos,
        )
        loop_start = time.perf_counter()
        bar = tqdm(range(n_episodes), desc=f"dmpo-record {spec.name}", unit="ep", disable=not progress)
        n_success = 0
        for i in bar:
            obs, _ = env.reset(seed=seed + i)
            chosen = expert.reset(env, np.random.default_rng([seed, i]), strategy=strategy)
            s_idx = strategies.index(chosen)
            quality = qualities[i] if qualities is not None else "expert"
            q_idx = QUALITIES.index(quality) if qualities is not None else None
            noise_rng = np.random.default_rng([seed, i, 1])
            success = False
            length = 0
            for _ in range(horizon):
                action = np.asarray(expert.act(env, obs), dtype=np.float32)  # keeps the expert's state current
                if quality == "noisy":
                    action = np.clip(action + noise_rng.normal(0.0, noise_std, action.shape), -1, 1).astype(np.float32)
                elif quality == "random":
                    action = noise_rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
                next_obs, env_reward, terminated, truncated, info = env.step(action)
                step_success = bool(info.get("is_success", False))
                success = success or step_success
                done = bool(terminated or truncated)
                step_reward = float(step_success) if reward == "sparse" else float(env_reward)
                dataset.add_frame(_frame(obs, action, step_reward, done, step_success, s_idx, cameras,
                                         spec.description, q_idx))
                obs = next_obs
                length += 1
                if done:
                    break
            total_steps += length
            n_success += success
            keep = success or not only_success
            if keep:
                episode_index = dataset.num_episodes
                dataset.save_episode()
            else:
                episode_index = None
                dataset.clear_episode_buffer()
            episodes.append(EpisodeRecord(i, seed + i, chosen, success, length, keep, episode_index, quality))
            bar.set_postfix(success=f"{n_success / (i + 1):.0%}", kept=sum(e.kept for e in episodes))
        bar.close()
        n_kept = sum(e.kept for e in episodes)
        if n_kept == 0:
            raise ValueError(
                f"the expert succeeded in none of the {n_episodes} episodes of {spec.name}, so only_success "
                "kept nothing and no dataset was written; record more episodes or drop --only-success"
            )
        loop_seconds = time.perf_counter() - loop_start
        dataset.finalize()
        report = _make_report(spec.name, root, repo_id, episodes, time.perf_counter() - start,
                              total_steps / loop_seconds if loop_seconds > 0 else float("inf"),
                              strategies, strategy, mixed_quality=qualities is not None)
        sidecar = {
            "format": "dmpo_record/1",
            "task": spec.name,
            "suite": spec.suite,
            "description": spec.description,
            "repo_id": repo_id,
            "seed": seed,
            "seeding": "episode i: env.reset(seed=seed + i), expert rng numpy.random.default_rng([seed, i])",
            "obs_type": obs_type,
            "image_size": image_size if cameras else None,
            "cameras": list(cameras),
            "use_videos": use_videos,
            "max_episode_steps": horizon,
            "only_success": only_success,
            "forced_strategy": strategy,
            "strategies": list(strategies),
            "n_episodes_attempted": n_episodes,
            "n_episodes_kept": report.n_kept,
            "n_frames": report.n_frames,
            "expert_success_rate": report.success_rate,
            "expert_success_rate_per_strategy": report.success_rate_per_strategy,
            "quality_mix": quality_mix or None,
            "noise_std": noise_std if quality_mix else None,
            "reward": reward,
            "qualities": list(QUALITIES) if quality_mix else None,
            "success_rate_per_quality": report.success_rate_per_quality,
            "episodes": [asdict(e) for e in episodes],
        }
        (tmp_root / "meta" / SIDECAR_NAME).write_text(json.dumps(sidecar, indent=2) + "\n")
        if root.exists():  # appeared while we were recording
            raise FileExistsError(f"dataset root {root} was created by someone else during recording; "
                                  f"nothing was written there (pick a new --root)")
        os.rename(tmp_root, root)
        shutil.rmtree(work_dir, ignore_errors=True)  # only the owner file is left there
    except BaseException:
        if dataset is not None:
            try:
                dataset.finalize()  # release writers / image threads before deleting their files
            except Exception:  # noqa: BLE001, S110  (the original error matters, not this one)
                pass
        if work_dir is not None:
            shutil.rmtree(work_dir, ignore_errors=True)
        raise
    finally:
        if env is not None:
            env.close()
        if hf_bars_were_on:
            _hf_progress_bars(True)
    if progress:
        print(report.summary())
    return report


# ---------------------------------------------------------------------- work folders of killed recordings
def _proc_stat(pid: int) -> tuple[str, str] | None:
    """``(state, start time in clock ticks since boot)`` of process ``pid`` from Linux ``/proc``, or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": field 3 (state) onwards
    return fields[0], fields[19]  # fields 3 and 22


def _boot_id() -> str:
    """This boot of this (Linux) machine; shared by the containers on it."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _pid_namespace() -> str:
    """The pid namespace of this process (a container has its own; pids only mean something inside one)."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def _claim_work_dir(root: Path) -> Path:
    """Create ``.<root name>.recording-<id>/`` beside ``root`` with an owner file (pid, its start time, host,
    boot id) that lets a later run tell a killed recording's folder from a live one."""
    import socket  # noqa: PLC0415

    work = root.parent / f".{root.name}.recording-{uuid.uuid4().hex[:8]}"
    work.mkdir()
    stat = _proc_stat(os.getpid())
    owner = {"pid": os.getpid(), "start": stat[1] if stat else None, "host": socket.gethostname(),
             "boot_id": _boot_id(), "pid_ns": _pid_namespace(), "root": str(root),
             "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:
        (work / OWNER_NAME).write_text(json.dumps(owner) + "\n")
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return work


def _owner_state(work: Path) -> tuple[str, str]:
    """Whether the recording that owns ``work`` is ``"live"``, ``"dead"`` or ``"unknown"``, and why.

    ``"dead"`` only when its process can be checked: same host, same boot, same pid namespace, and the pid
    is gone, a zombie, or now another process (a different start time). Anything else that is not provably
    live is ``"unknown"`` (kept): a folder on a shared disk may belong to a recording elsewhere."""
    import socket  # noqa: PLC0415

    try:
        owner = json.loads((work / OWNER_NAME).read_text())
        pid = int(owner["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown", "no owner recorded"
    if pid <= 0:
        return "unknown", "no owner recorded"
    if owner.get("host") != socket.gethostname():
        return "unknown", f"recorded on host {owner.get('host')}"
    if owner.get("boot_id", "") != _boot_id():
        return "unknown", "recorded before a restart or on another machine"
    if owner.get("pid_ns", "") != _pid_namespace():
        return "unknown", "recorded in another container"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "dead", f"process {pid} is gone"
    except PermissionError:
        pass  # alive, another user's
    except OSError:
        return "unknown", f"process {pid} cannot be checked"
    stat = _proc_stat(pid)
    if stat is not None and stat[0] == "Z":
        return "dead", f"process {pid} is gone"
    if stat is not None and owner.get("start") is not None and stat[1] != owner["start"]:
        return "dead", f"process {pid} is gone (its id now belongs to another process)"
    return "live", f"process {pid} is recording"


def _size_kb(path: Path) -> float:
    total = 0
    for f in path.rglob("*"):
        try:
            total += f.stat().st_size if f.is_file() else 0
        except OSError:
            pass
    return total / 1024


def _clean_stale_recordings(parent: Path) -> None:
    """Remove the work folders (``.<name>.recording-<id>``) in ``parent`` whose recording was killed
    (``kill -9``, a crash: its process is gone), one line each on stderr; folders of live recordings are
    left alone, and those whose owner cannot be checked (another host or container, before a restart, an
    earlier version) are kept and named in one line."""
    unknown = []
    for work in sorted(parent.glob(".*.recording-*")):
        if not work.is_dir():
            continue
        state, why = _owner_state(work)
        if state == "dead":
            kb = _size_kb(work)
            shutil.rmtree(work, ignore_errors=True)
            if not work.exists():
                print(f"dmpo-record: removed {work} ({kb:.0f} KB), left by a killed recording ({why})",
                      file=sys.stderr)
        elif state == "unknown":
            unknown.append(f"{work} ({why}, {_size_kb(work):.0f} KB)")
    if unknown:
        print(f"dmpo-record: kept {len(unknown)} folder(s) of interrupted recordings whose owner is unknown: "
              f"{', '.join(unknown)}; delete them if no dmpo-record is writing there", file=sys.stderr)


def _hf_progress_bars(enable: bool) -> bool:
    """Enable/disable the progress bars of HF ``datasets``; returns whether they were enabled."""
    try:
        from datasets.utils import logging as hf_logging  # noqa: PLC0415
    except ImportError:  # pragma: no cover
        return False
    was = hf_logging.is_progress_bar_enabled()
    (hf_logging.enable_progress_bar if enable else hf_logging.disable_progress_bar)()
    return was


def _make_report(task: str, root: Path, repo_id: str, episodes: list[EpisodeRecord], seconds: float,
                 frames_per_second: float, strategies: tuple[str, ...], forced: str | None,
                 mixed_quality: bool = False) -> RecordReport:
    order = [s for s in strategies if forced is None or s == forced]
    counts = Counter(e.strategy for e in episodes)
    wins = Counter(e.strategy for e in episodes if e.success)
    return RecordReport(
        task=task,
        root=root,
        repo_id=repo_id,
        n_episodes=len(episodes),
        n_kept=sum(e.kept for e in episodes),
        n_frames=sum(e.length for e in episodes if e.kept),
        success_rate=sum(e.success for e in episodes) / len(episodes),
        success_rate_per_strategy={s: (wins[s] / counts[s] if counts[s] else None) for s in order},
        episodes_per_strategy={s: counts[s] for s in order},
        seconds=seconds,
        frames_per_second=frames_per_second,
        episodes=episodes,
        success_rate_per_quality=_rates_per_quality(episodes) if mixed_quality else None,
    )


def _rates_per_quality(episodes: list[EpisodeRecord]) -> dict[str, float]:
    counts = Counter(e.quality for e in episodes)
    wins = Counter(e.quality for e in episodes if e.success)
    return {q: wins[q] / counts[q] for q in QUALITIES if counts[q]}


# ---------------------------------------------------------------------- CLI
@dataclass
class RecordConfig:
    """``dmpo-record``: scripted-expert demonstrations of a simulated task -> a LeRobotDataset v3
    (observation.state, optional observation.images.<camera>, action, next.reward, next.done,
    next.success, a task string). Episode i uses env seed seed + i, so the same options always give the
    same dataset. Flags are draccus-style, like lerobot-train and dmpo-finetune::

        dmpo-record --task=PickCube-v1 --root=data/pickcube --n_episodes=100
        dmpo-record --task=PickCube-v1 --root=data/pickcube_px --n_episodes=50 --obs_type=pixels_agent_pos \\
            --image_size=64 --only_success=true
        dmpo-record --task=PickCube-v1 --root=data/pickcube_mixed --n_episodes=200 \\
            --quality_mix=expert=0.4,noisy=0.4,random=0.2 --reward=sparse
        dmpo-record --list_tasks=true

    then ``lerobot-train --policy.type=dmpo --dataset.repo_id=local/pickcube --dataset.root=data/pickcube ...``
    and ``lerobot-eval --policy.path=CKPT --env.type=maniskill --env.task=PickCube-v1``.
    """

    task: str = ""  # task name (--list_tasks=true lists them), e.g. PickCube-v1, FetchPickAndPlace-v4
    root: str = ""  # output dataset directory; must not exist yet (never overwritten)
    n_episodes: int = 50  # episodes to attempt
    seed: int = 0  # base seed: episode i uses env seed seed + i
    obs_type: str = "state"  # 'state' (agent_pos only) or 'pixels_agent_pos' (adds every camera of the task)
    image_size: int = 64  # side of the square camera images (pixels_agent_pos only)
    only_success: bool = False  # keep only the episodes in which the expert succeeded
    repo_id: str | None = None  # dataset id stored in the metadata (default: local/<root directory name>)
    use_videos: bool = False  # store cameras as MP4 videos instead of PNG images (images load faster on CPU)
    strategy: str | None = None  # force one expert strategy (default: drawn at random per episode)
    max_episode_steps: int | None = None  # episode time limit (default: the task's)
    progress: bool = True  # progress bar
    list_tasks: bool = False  # list the known tasks and exit
    quality_mix: str = ""  # mixed-quality data for offline RL, e.g. expert=0.5,noisy=0.3,random=0.2
    noise_std: float = 0.3  # action noise std of the 'noisy' episodes
    reward: str = "env"  # next.reward: 'env' (the env's reward) or 'sparse' (1.0 on success, else 0.0)

    def __post_init__(self) -> None:
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"--obs_type={self.obs_type!r} is unknown; choose one of {list(OBS_TYPES)}")
        for name in ("n_episodes", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.reward not in REWARDS:
            raise ValueError(f"--reward={self.reward!r} is unknown; choose one of {list(REWARDS)}")
        if self.quality_mix:
            parse_quality_mix(self.quality_mix, self.n_episodes)


class Terminated(BaseException):
    """SIGTERM or SIGHUP during ``dmpo-record``: raised in the main thread like KeyboardInterrupt for
    Ctrl-C, so that the recording is cleaned up the same way (exit status 128 + signal number)."""

    def __init__(self, signum: int) -> None:
        import signal  # noqa: PLC0415

        super().__init__(signum)
        self.signum = signum
        self.name = signal.Signals(signum).name


def _on_termination(signum, frame) -> None:
    import signal  # noqa: PLC0415

    signal.signal(signum, signal.SIG_IGN)  # a repeated signal must not interrupt the cleanup
    raise Terminated(signum)


def _raise_on_termination() -> dict:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` (main thread only; an ignored one, e.g. SIGHUP under
    nohup, stays ignored). Returns the previous handlers for :func:`_restore_handlers`."""
    import signal  # noqa: PLC0415
    import threading  # noqa: PLC0415

    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, _on_termination)
    return previous


def _restore_handlers(previous: dict) -> None:
    import signal  # noqa: PLC0415

    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _written(root: str, root_existed: bool) -> str:
    """The end of the message after an interruption: whether the dataset had made it to ``root`` (the
    signal came after the final rename)."""
    path = Path(root).expanduser().absolute()
    done = not root_existed and (path / "meta" / SIDECAR_NAME).is_file()
    return f"the dataset had been written to {path}" if done else "no dataset was written"


# the argparse spellings of earlier versions, still accepted
_LEGACY_FLAGS = {"--only-success": "--only_success=true", "--video": "--use_videos=true",
                 "--no-progress": "--progress=false", "--list-tasks": "--list_tasks=true"}


def _normalise_argv(argv: list[str]) -> list[str]:
    out = []
    for a in argv:
        if a in _LEGACY_FLAGS:
            a = _LEGACY_FLAGS[a]
        elif a.startswith("--") and not a.startswith("--help"):
            name, eq, value = a[2:].partition("=")
            a = "--" + name.replace("-", "_") + eq + value
        out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    import draccus
    from draccus.utils import ParsingError

    args = _normalise_argv(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = draccus.parse(RecordConfig, args=args)
    except (ValueError, ParsingError) as e:  # a bad value, or a field check of RecordConfig
        print(f"dmpo-record: error: {e.__cause__ or e}", file=sys.stderr)
        return 2
    if cfg.list_tasks:
        for name in list_tasks():
            spec = get_task(name)
            print(f"{name:24s} suite={spec.suite:18s} state_dim={spec.state_dim:<3d} action_dim={spec.action_dim} "
                  f"cameras={','.join(spec.cameras) or '-'}  strategies={','.join(spec.make_expert().strategies)}")
        return 0
    if not cfg.task or not cfg.root:
        print("dmpo-record: error: --task and --root are required (--list_tasks=true lists the task names)",
              file=sys.stderr)
        return 2
    root_existed = Path(cfg.root).expanduser().exists()  # (then record_dataset refuses it)
    handlers = _raise_on_termination()
    try:
        report = record_dataset(
            cfg.task, cfg.root, cfg.n_episodes, seed=cfg.seed, obs_type=cfg.obs_type,
            image_size=cfg.image_size, only_success=cfg.only_success, repo_id=cfg.repo_id,
            use_videos=cfg.use_videos, strategy=cfg.strategy, max_episode_steps=cfg.max_episode_steps,
            progress=cfg.progress, quality_mix=cfg.quality_mix or None, noise_std=cfg.noise_std, reward=cfg.reward,
        )
    except (ValueError, FileExistsError) as e:
        print(f"dmpo-record: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dmpo-record: interrupted; {_written(cfg.root, root_existed)}", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"dmpo-record: terminated ({e.name}); {_written(cfg.root, root_existed)}", file=sys.stderr)
        return 128 + e.signum
    finally:
        _restore_handlers(handlers)
    if not cfg.progress:  # with the bar on, record_dataset printed it already
        print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
