"""PPO fine-tuning of a DMPO (one-step MeanFlow) LeRobot checkpoint with TorchRL, in one file.

CleanRL-style: every step of the algorithm is written out below. The console script
``dmpo-finetune`` (torchrl_ext/finetune.py) is the same loop plus resuming, periodic checkpoints
and metric files.

    python examples/finetune_dmpo.py --checkpoint=outputs/bc/checkpoints/last/pretrained_model \\
        --task=FetchReach-v4 --total_env_steps=50000

    # no simulator, random-init checkpoint, ~1 min on a CPU core:
    python examples/finetune_dmpo.py --task=toy_reach --checkpoint=""

The result in ``--output_dir/pretrained_model`` is a LeRobot checkpoint:
``lerobot-eval --policy.path=<it> --env.type=gymnasium_robotics --env.task=FetchReach-v4``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives.value import GAE
from tqdm import tqdm

import lerobot_dmpo  # noqa: F401  (registers the dmpo policy type)
from torchrl_ext.actors import DMPOActor, make_dmpo_critic
from torchrl_ext.envs import executed_env_steps, make_dmpo_env
from torchrl_ext.finetune import evaluate, save_lerobot_checkpoint
from torchrl_ext.objectives.dmpo import BCSchedule, DMPOLoss
from torchrl_ext.testing import tiny_dmpo_policy


@dataclass
class Args:
    checkpoint: str = ""  # BC checkpoint folder or Hub id ("" with toy_reach: a random tiny policy)
    task: str = "toy_reach"
    output_dir: str = "outputs/example_finetune"
    seed: int = 0
    num_envs: int = 8
    total_env_steps: int = 30_000
    env_steps_per_batch: int = 1024
    num_epochs: int = 5
    minibatch_size: int = 128
    actor_lr: float = 3e-5  # small: the exploration std is small, so the policy is sensitive
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per env step; a decision of n_action_steps steps is discounted gamma**n
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    target_kl: float = 0.05
    max_grad_norm: float = 1.0
    critic_warmup_iters: int = 1
    bc_coeff: float = 0.05  # lambda_BC(0); decays exponentially
    bc_rate: float = 0.95
    exploration_sigma_min: float = 0.1
    exploration_sigma_max: float = 1.0
    reward_scale: float = 0.1
    eval_every: int = 5
    eval_episodes: int = 10


def main(args: Args) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    # 1. The policy to fine-tune and its LeRobot processors (normalise obs / unnormalise actions).
    if args.checkpoint:
        actor = DMPOActor.from_pretrained(args.checkpoint)
    elif args.task == "toy_reach":
        policy, pre, post = tiny_dmpo_policy(4, 2, seed=args.seed)
        actor = DMPOActor(policy, preprocessor=pre, postprocessor=post)
    else:
        raise ValueError("--checkpoint is required for simulator tasks")
    actor.set_exploration_bounds(args.exploration_sigma_min, args.exploration_sigma_max)
    critic = make_dmpo_critic(actor)

    # 2. Envs in LeRobot's observation layout; each decision executes n_action_steps actions.
    env = make_dmpo_env(args.task, actor, num_envs=args.num_envs)
    eval_env = make_dmpo_env(args.task, actor)
    env.set_seed(args.seed)

    # 3. Loss (clipped PPO + BC to the frozen initial policy), advantages, optimisers.
    loss_fn = DMPOLoss(actor, critic, clip_epsilon=args.clip_epsilon, entropy_coeff=0.0,
                       loss_critic_type="l2", normalize_advantage=True,
                       bc_schedule=BCSchedule("exponential", args.bc_coeff, 0.0, rate=args.bc_rate))
    gae = GAE(gamma=args.gamma ** actor.n_action_steps, lmbda=args.gae_lambda, value_network=critic)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr)

    decisions = max(args.num_envs, args.env_steps_per_batch // actor.n_action_steps // args.num_envs * args.num_envs)
    collector = Collector(env, actor, frames_per_batch=decisions,
                          total_frames=args.total_env_steps // actor.n_action_steps)
    buffer = ReplayBuffer(storage=LazyTensorStorage(decisions), sampler=SamplerWithoutReplacement(),
                          batch_size=args.minibatch_size)

    print("before fine-tuning:", evaluate(actor, eval_env, args.eval_episodes, seed=10_000))
    bar = tqdm(total=args.total_env_steps, unit="step")
    t0 = time.perf_counter()
    for it, data in enumerate(collector, start=1):
        data["next", "reward"] = data["next", "reward"] * args.reward_scale
        with torch.no_grad():
            gae(data)  # writes "advantage" and "value_target"
        buffer.empty()
        buffer.extend(data.reshape(-1))
        train_actor = it > args.critic_warmup_iters  # critic warm-up
        for _epoch in range(args.num_epochs):
            kl = 0.0
            for _ in range(decisions // args.minibatch_size):
                out = loss_fn(buffer.sample())
                kl = float(out["approx_kl"])
                if train_actor and kl > 1.5 * args.target_kl:  # target-KL early stopping
                    break
                actor_loss = out["loss_objective"] + out["loss_entropy"] + out["loss_bc"]
                total = out["loss_critic"] + (actor_loss if train_actor else 0.0)
                actor_opt.zero_grad()
                critic_opt.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
                critic_opt.step()
                if train_actor:
                    actor_opt.step()
            if train_actor and kl > 1.5 * args.target_kl:
                break
        if train_actor:
            loss_fn.step_schedule()  # lambda_BC(n)

        done = data["next", "done"].squeeze(-1)
        log = {
            "kl": kl, "clip_frac": float(out["clip_fraction"]),
            "expl_var": float(out["explained_variance"].mean()), "v_loss": float(out["loss_critic"]),
            "fps": executed_env_steps(data) / (time.perf_counter() - t0 + 1e-9),
        }
        if done.any():
            log["return"] = float(data["next", "episode_reward"].squeeze(-1)[done].mean())
            log["success"] = float(data["next", "is_success"].squeeze(-1)[done].float().mean())
        if it % args.eval_every == 0:
            log.update(evaluate(actor, eval_env, args.eval_episodes, seed=10_000))
        t0 = time.perf_counter()
        bar.update(executed_env_steps(data))
        bar.set_postfix({k: f"{v:.3g}" for k, v in log.items()})
    bar.close()
    collector.shutdown()
    print("after fine-tuning:", evaluate(actor, eval_env, args.eval_episodes, seed=10_000))

    # 4. Save as a LeRobot checkpoint (EMA synced from the trained weights, processors included).
    path = save_lerobot_checkpoint(actor, Path(args.output_dir) / "pretrained_model")
    print("saved", path)


if __name__ == "__main__":
    main(draccus.parse(Args))
