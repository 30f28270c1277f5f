"""PPO fine-tuning of a DMPO (one-step MeanFlow) LeRobot checkpoint with TorchRL, in one file.

CleanRL-style: every step of the algorithm is written out below; the PPO epochs themselves are
``torchrl_ext.ppo.ppo_update``, the same function the console script ``dmpo-finetune``
(torchrl_ext/finetune/) runs (which adds the other algorithms, resuming, periodic checkpoints and
metric files).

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

import lerobot_policy_dmpo  # noqa: F401  (registers the dmpo policy type, as LeRobot's plugin discovery does)
from lerobot_dmpo.envs.tasks import held_out_seed
from torchrl_ext.actors import DMPOActor
from torchrl_ext.checkpoint import save_lerobot_checkpoint
from torchrl_ext.critics import make_dmpo_critic
from torchrl_ext.envs import executed_env_steps, make_dmpo_env
from torchrl_ext.objectives.dmpo import BCSchedule, DMPOLoss
from torchrl_ext.ppo import PPOUpdateConfig, episode_stats, ppo_update
from torchrl_ext.testing import tiny_dmpo_policy
from torchrl_ext.training import evaluate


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
    update_cfg = PPOUpdateConfig(num_epochs=args.num_epochs, minibatch_size=args.minibatch_size,
                                 target_kl=args.target_kl, max_grad_norm=args.max_grad_norm)

    eval_seed = held_out_seed(args.seed)  # disjoint from the demonstrations' and the training envs' seeds
    print("before fine-tuning:", evaluate(actor, eval_env, args.eval_episodes, seed=eval_seed))
    bar = tqdm(total=args.total_env_steps, unit="step")
    t0 = time.perf_counter()
    for it, data in enumerate(collector, start=1):
        data["next", "reward"] = data["next", "reward"] * args.reward_scale
        with torch.no_grad():
            gae(data)  # writes "advantage" and "value_target"
        train_actor = it > args.critic_warmup_iters  # critic warm-up
        # PPO epochs over minibatches, target-KL early stopping, per-network grad clipping
        stats = ppo_update(loss_fn, data, buffer, actor_opt, critic_opt, update_cfg, train_actor=train_actor)
        if train_actor:
            loss_fn.step_schedule()  # lambda_BC(n)

        log = {k: stats[k] for k in ("approx_kl", "clip_fraction", "explained_variance", "loss_critic") if k in stats}
        log["fps"] = executed_env_steps(data) / (time.perf_counter() - t0 + 1e-9)
        log.update(episode_stats(data))  # return / success of the episodes that ended
        if it % args.eval_every == 0:
            log.update(evaluate(actor, eval_env, args.eval_episodes, seed=eval_seed))
        t0 = time.perf_counter()
        bar.update(executed_env_steps(data))
        bar.set_postfix({k: f"{v:.3g}" for k, v in log.items()})
    bar.close()
    collector.shutdown()
    print("after fine-tuning:", evaluate(actor, eval_env, args.eval_episodes, seed=eval_seed))

    # 4. Save as a LeRobot checkpoint (EMA synced from the trained weights, processors included).
    path = save_lerobot_checkpoint(actor, Path(args.output_dir) / "pretrained_model")
    print("saved", path)


if __name__ == "__main__":
    main(draccus.parse(Args))
