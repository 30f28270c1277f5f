"""LeRobotDataset -> macro-step transitions of ``dmpo-qlearn`` (see the package docstring)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["load_transitions"]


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
    keys = list(actor.model_keys)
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
    want = {**{k: tuple(actor.config.input_features[k].shape) for k in keys}, "action": (actor.action_dim,)}
    wrong = [f"`{k}` is {tuple(raw[k].shape[1:])} in the dataset, {want[k]} in the policy" for k in want
             if tuple(raw[k].shape[1:]) != want[k]]
    if wrong:
        raise ValueError(f"the dataset {root} does not fit the checkpoint: {'; '.join(wrong)}. Record the dataset "
                         "on the task the checkpoint was trained on (or train the checkpoint on this dataset)")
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

