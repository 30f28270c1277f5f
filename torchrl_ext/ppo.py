"""One PPO iteration, shared by ``dmpo-finetune``, the CleanRL-style example
and the benchmarks (every algorithm: DMPO, DPPO, FPO, TorchRL's Gaussian PPO).

:func:`ppo_update` takes a collected batch whose advantages are already computed (GAE), and runs
``num_epochs`` passes of minibatches through any TorchRL PPO loss: the critic loss (``loss_critic``)
steps the critic's optimiser, every other ``loss_*`` entry the actor's; gradients are clipped per
network; the epochs stop early once the approximate KL exceeds ``1.5 * target_kl``
(``approx_kl`` where the loss gives it, else TorchRL's ``kl_approx``). During the critic warm-up
(``train_actor=False``) only the critic learns.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

__all__ = ["NonFiniteBatchError", "PPOUpdateConfig", "check_finite", "episode_stats", "ppo_update"]

LOGGED = ("approx_kl", "kl_approx", "clip_fraction", "explained_variance", "loss_critic", "loss_objective",
          "loss_bc", "bc_mse", "entropy", "ESS", "cfm_loss")


@dataclass
class PPOUpdateConfig:
    num_epochs: int = 10
    minibatch_size: int = 256
    target_kl: float | None = 0.1
    max_grad_norm: float = 1.0


def ppo_update(loss, data: TensorDictBase, buffer, actor_opt, critic_opt, cfg: PPOUpdateConfig, *,
               train_actor: bool = True) -> dict[str, float]:
    """PPO epochs over ``data`` (flattened into ``buffer``, a replay buffer without replacement whose
    batch size is the minibatch); returns the mean of each logged diagnostic and the epoch counters."""
    actor_params = [p for p in loss.actor_network.parameters() if p.requires_grad]
    critic_params = [p for p in loss.critic_network.parameters() if p.requires_grad]
    buffer.empty()
    buffer.extend(data.reshape(-1))
    num_minibatches = max(1, data.numel() // cfg.minibatch_size)
    stats: dict[str, list[float]] = {}
    stopped_early, epochs_done = False, 0
    for _ in range(cfg.num_epochs):
        for _ in range(num_minibatches):
            out = loss(buffer.sample())
            kl = float(out["approx_kl"] if "approx_kl" in out.keys() else out["kl_approx"])
            if train_actor and cfg.target_kl is not None and kl > 1.5 * cfg.target_kl:
                stopped_early = True
                break
            critic_loss = out["loss_critic"]
            actor_loss = sum(v for k, v in out.items() if k.startswith("loss_") and k != "loss_critic")
            actor_opt.zero_grad(set_to_none=True)
            critic_opt.zero_grad(set_to_none=True)
            (critic_loss + actor_loss if train_actor else critic_loss).backward()
            torch.nn.utils.clip_grad_norm_(critic_params, cfg.max_grad_norm)
            critic_opt.step()
            if train_actor:
                gn = torch.nn.utils.clip_grad_norm_(actor_params, cfg.max_grad_norm)
                actor_opt.step()
                stats.setdefault("actor_grad_norm", []).append(float(gn))
            for key in LOGGED:
                if key in out.keys():
                    stats.setdefault(key, []).append(float(out[key].detach().float().mean()))
        if stopped_early:
            break
        epochs_done += 1
    row: dict[str, float] = {k: sum(v) / len(v) for k, v in stats.items()}
    row.update({"epochs": epochs_done, "early_stop": stopped_early, "actor_trained": train_actor})
    return row


class NonFiniteBatchError(ValueError):
    """A collected batch holds NaN / inf in an observation, the reward or the action."""


def check_finite(data: TensorDictBase, keys, *, iteration: int) -> None:
    """Refuse a collected batch (``[num_envs, steps]``) with NaN / inf in any of ``keys`` (looked up
    at the root and under ``"next"``), before it reaches GAE or the optimiser: the error names the key,
    the count and the first env / step, so nothing non-finite ever enters the weights."""
    for key in keys:
        for full in (key, ("next", *((key,) if isinstance(key, str) else key))):
            if full not in data.keys(include_nested=True):
                continue
            x = data.get(full)
            if not x.is_floating_point():
                continue
            bad = ~torch.isfinite(x)
            if bad.any():
                where = bad.reshape(*data.batch_size, -1).any(-1).nonzero()[0].tolist()
                raise NonFiniteBatchError(
                    f"iteration {iteration}: the collected batch holds {int(bad.sum())} NaN/inf values in "
                    f"{full!r} (first at batch index {where}); the batch was discarded before any update, "
                    "so the weights and checkpoints/last are as after the previous iteration. Check the "
                    "environment (a simulator that diverged, a reward that divides by zero) and resume"
                )


def episode_stats(data: TensorDictBase) -> dict[str, float]:
    """Return and success of the episodes that ended in a collected batch."""
    done = data["next", "done"].squeeze(-1)
    if not done.any():
        return {}
    return {
        "train_return": float(data["next", "episode_reward"].squeeze(-1)[done].mean()),
        "train_success": float(data["next", "is_success"].squeeze(-1)[done].float().mean()),
        "train_episodes": int(done.sum()),
    }
