"""Evidence: PPO fine-tuning lifts an imperfect BC policy; Gaussian PPO from scratch beside it.

One run, all with the real command-line tools of the package and of LeRobot:

1. ``dmpo-record``    a few scripted-expert demonstrations of ``--task``
2. ``lerobot-train``  BC of ``--policy.type=dmpo`` on them, kept short so that success is imperfect
3. ``lerobot-eval``   success of the BC checkpoint (``--eval-episodes`` episodes)
4. ``dmpo-finetune``  PPO fine-tuning (TorchRL Collector + GAE + DMPOLoss), evaluated periodically
5. ``lerobot-eval``   success of the fine-tuned checkpoint, same episodes as in 3
6. TorchRL's stock ``ClipPPOLoss`` with a Gaussian MLP actor (``ProbabilisticActor`` + ``TanhNormal``,
   ``ValueOperator`` critic, ``Collector`` + ``GAE``) trained from scratch on the same task, reward
   and env-step budget, evaluated on the same episodes

and writes ``<out>/evidence.md`` (table with 95% Wilson intervals, env steps, wall time),
``<out>/evidence.png`` (success vs env steps) and ``<out>/evidence.json``.

Evaluation protocol. Every evaluation uses the same episodes: env seeds ``seed + 1_000_000 + i``,
``i < --eval-episodes`` (disjoint from the demonstration seeds ``seed + i`` and the training seeds).
Two numbers per DMPO checkpoint: ``lerobot-eval`` (the policy as LeRobot runs it: initial noise
``e ~ N(0, I)``, seeded) and the deterministic ``e = 0`` action (``dmpo-finetune``'s evaluation, which
is also what the curve shows). The Gaussian policy is evaluated with its mean action (it is not a
LeRobot checkpoint). Both PPO runs get the task's own reward (sparse for Fetch: 1 on the success
step, which ends the episode) and the task's time limit.

Env steps. ``dmpo-finetune`` counts ``decisions x n_action_steps``, an upper bound (a chunk cut
short by the end of an episode counts in full), so DMPO is charged at least the steps it used; the
Gaussian run counts single env steps exactly, including the random-action steps used to set its
observation normalisation.

    .venv/bin/python examples/benchmarks/finetune_evidence.py --out outputs/finetune_evidence
    .venv/bin/python examples/benchmarks/finetune_evidence.py --quick --out /tmp/evidence_smoke

Defaults (FetchPickAndPlace-v4, 50 demos, 1000 BC steps, 409,600 PPO env steps, 50 eval episodes)
take about 43 min on 2 CPU cores with 1 thread per stage: BC ~4 min, dmpo-finetune ~18 min,
Gaussian PPO ~20 min (its 10 epochs x 32 minibatches per 2048 steps dominate). The measured
numbers are in ``examples/benchmarks/results/finetune_evidence.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from lerobot_dmpo.reporting import held_out_seed, lerobot_eval, lerobot_train, prepare_output_dir, run_logged

# dmpo-finetune options found by short probes on FetchReach-v4 / FetchPickAndPlace-v4; any of them
# can be overridden with --dmpo-arg=--name=value.
DMPO_DEFAULTS = {
    "num_envs": 16,
    "env_steps_per_batch": 2048,  # 512 decisions of n_action_steps=4 per PPO iteration
    "num_epochs": 10,
    "minibatch_size": 256,
    "actor_lr": 5e-6,  # the one-step chunk policy is very sensitive: 2e-5 gives approx_kl ~1-5
    "critic_lr": 1e-3,
    "exploration_sigma_min": 0.1,
    "exploration_sigma_max": 0.5,
    "target_kl": 0.1,
    "critic_warmup_iters": 3,
    "bc_coeff": 0.0,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "reward_scale": 1.0,
}

QUICK = {"demos": 2, "bc_steps": 20, "ppo_env_steps": 1024, "eval_episodes": 3, "eval_every_steps": 512}


# ----------------------------------------------------------------------------- helpers
def rate_with_ci(successes: int, n: int) -> dict:
    from lerobot_dmpo.reporting import wilson_interval

    return {"success_rate": successes / n if n else float("nan"), "successes": successes, "n_episodes": n,
            "ci95": wilson_interval(successes, n)}


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------- Gaussian PPO baseline
def gaussian_ppo(task: str, total_env_steps: int, *, eval_every_steps: int, eval_episodes: int, seed: int,
                 out: Path, threads: int, num_envs: int = 16, frames_per_batch: int = 2048,
                 num_epochs: int = 10, minibatch_size: int = 64, lr: float = 3e-4, gamma: float = 0.99,
                 gae_lambda: float = 0.95, clip_epsilon: float = 0.2, entropy_coeff: float = 0.0,
                 max_grad_norm: float = 0.5, norm_steps: int = 1024) -> dict:
    """TorchRL's stock PPO from scratch (``dmpo-finetune --algo=gaussian``: ``ClipPPOLoss``, TanhNormal MLP
    actor, MLP critic) with CleanRL-style hyper-parameters, on the same base envs as ``dmpo-finetune``
    (task reward, time limit, ``is_success``), one action per env step, evaluated on the same held-out
    seeds (``held_out_seed(seed)``). Writes ``metrics.jsonl`` under ``out``."""
    from torchrl_ext.finetune import FinetuneConfig, run

    t_start = time.perf_counter()
    summary = run(FinetuneConfig(
        algo="gaussian", task=task, output_dir=str(out), seed=seed, torch_threads=threads, num_envs=num_envs,
        total_env_steps=total_env_steps, env_steps_per_batch=frames_per_batch, num_epochs=num_epochs,
        minibatch_size=minibatch_size, actor_lr=lr, critic_lr=lr, gamma=gamma, gae_lambda=gae_lambda,
        clip_epsilon=clip_epsilon, entropy_coeff=entropy_coeff, target_kl=None, max_grad_norm=max_grad_norm,
        critic_warmup_iters=0, eval_every=max(1, eval_every_steps // frames_per_batch), eval_episodes=eval_episodes,
        save_every=0, progress=False, gaussian_norm_steps=norm_steps))
    final = summary["final_eval"]
    return {"final_eval": final, "env_steps": summary["env_steps"], "seconds": time.perf_counter() - t_start,
            "successes": round(final["eval_success"] * eval_episodes)}


# ----------------------------------------------------------------------------- report
def plot(path: Path, task: str, dmpo_rows: list[dict], gauss_rows: list[dict], bc_lerobot: dict,
         ft_lerobot: dict, n_eval: int, demos: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_dmpo.reporting import wilson_interval

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=130)

    def curve(rows: list[dict], label: str, color: str) -> None:
        rows = [r for r in rows if "eval_success" in r]
        seen: dict[int, dict] = {}
        for r in rows:
            seen[int(r["env_steps"])] = r  # the final row repeats the last periodic one
        xs = sorted(seen)
        ys = [100 * seen[x]["eval_success"] for x in xs]
        ci = [wilson_interval(round(seen[x]["eval_success"] * n_eval), n_eval) for x in xs]
        ax.plot(xs, ys, marker="o", ms=3.5, color=color, label=label)
        ax.fill_between(xs, [100 * lo for lo, _ in ci], [100 * hi for _, hi in ci], color=color, alpha=0.12)

    curve(dmpo_rows, "BC + DMPO-PPO (dmpo-finetune), e = 0", "#C44E52")
    curve(gauss_rows, "Gaussian PPO from scratch (ClipPPOLoss), mean action", "#4C72B0")
    if dmpo_rows and "eval_success" in dmpo_rows[0]:
        ax.scatter([0], [100 * dmpo_rows[0]["eval_success"]], marker="*", s=220, color="black", zorder=5,
                   label=f"BC start ({demos} demos), e = 0")
    x_end = max([r["env_steps"] for r in dmpo_rows] or [1])
    for ev, name, color, x in ((bc_lerobot, "BC", "#55A868", 0), (ft_lerobot, "BC + DMPO-PPO", "#8172B2", x_end)):
        if ev:
            lo, hi = ev["ci95"]
            y = 100 * ev["success_rate"]
            ax.errorbar([x], [y], yerr=[[y - 100 * lo], [100 * hi - y]], fmt="s", ms=6, capsize=4, color=color,
                        zorder=6, label=f"{name}: lerobot-eval (95% CI)")
    ax.set(xlabel="environment steps", ylabel=f"success rate (%), {n_eval} eval episodes", ylim=(-3, 103),
           title=f"{task}: PPO fine-tuning of BC vs PPO from scratch")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(ev: dict) -> str:
    lo, hi = ev["ci95"]
    return f"{100 * ev['success_rate']:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}] | {ev['successes']}/{ev['n_episodes']}"


def write_report(out: Path, args: argparse.Namespace, res: dict) -> Path:
    r = res
    bc_det, ft_det, g = r["bc_deterministic"], r["ppo_deterministic"], r["gaussian"]
    lines = [
        f"# PPO fine-tuning evidence: {args.task}", "",
        f"`{r['command']}`", "",
        f"{args.demos} scripted demonstrations ({r['record'].get('n_frames', '?')} frames), "
        f"`lerobot-train --policy.type=dmpo` for {args.bc_steps} steps; PPO budget {args.ppo_env_steps} env steps; "
        f"every evaluation on the same {args.eval_episodes} episodes (env seeds {r['eval_seed']}..."
        f"{r['eval_seed'] + args.eval_episodes - 1}). 95% Wilson intervals.", "",
        "| policy | evaluation | success | 95% CI | successes | env steps | training wall time (s) |",
        "|---|---|---|---|---|---|---|",
        f"| BC ({args.demos} demos) | `lerobot-eval` (e ~ N(0, I)) | {_fmt(r['bc_lerobot'])} | 0 | "
        f"{r['times']['bc_train']:.0f} (lerobot-train) |",
        f"| BC ({args.demos} demos) | deterministic e = 0 | {_fmt(bc_det)} | 0 | |",
        f"| BC + DMPO-PPO | `lerobot-eval` (e ~ N(0, I)) | {_fmt(r['ppo_lerobot'])} | {r['ppo_env_steps']} | "
        f"{r['times']['dmpo_finetune']:.0f} (dmpo-finetune) |",
        f"| BC + DMPO-PPO | deterministic e = 0 | {_fmt(ft_det)} | {r['ppo_env_steps']} | |",
        f"| Gaussian PPO from scratch | mean action | {_fmt(g)} | {g['env_steps']} | {g['seconds']:.0f} |",
        "",
        f"Change from fine-tuning: **{100 * (r['ppo_lerobot']['success_rate'] - r['bc_lerobot']['success_rate']):+.1f} "
        f"points** with `lerobot-eval`, {100 * (ft_det['success_rate'] - bc_det['success_rate']):+.1f} points "
        "deterministic.", "",
        "Wall time per stage (s, periodic evaluations included): "
        + ", ".join(f"{k} {v:.0f}" for k, v in r["times"].items()) + ".", "",
        "![curve](evidence.png)", "",
        "dmpo-finetune options: `" + " ".join(r["dmpo_args"]) + "`", "",
        "Env steps of DMPO count decisions x n_action_steps (an upper bound: a chunk cut short by the end of "
        "an episode counts in full); the Gaussian run counts single steps, including its "
        "observation-normalisation steps. Both use the task's reward and time limit.",
    ]
    path = out / "evidence.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchPickAndPlace-v4", help="task of `dmpo-record --list-tasks`")
    p.add_argument("--demos", type=int, default=50, help="demonstrations recorded (successful ones kept)")
    p.add_argument("--bc-steps", type=int, default=1000, help="lerobot-train steps")
    p.add_argument("--bc-batch-size", type=int, default=64)
    p.add_argument("--ppo-env-steps", type=int, default=409_600, help="env-step budget of each PPO run")
    p.add_argument("--eval-episodes", type=int, default=50, help="episodes per evaluation")
    p.add_argument("--eval-every-steps", type=int, default=32_768, help="periodic evaluation interval (env steps)")
    p.add_argument("--out", default="outputs/finetune_evidence")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch / OMP threads of every stage")
    p.add_argument("--dmpo-arg", action="append", default=[], metavar="--NAME=VALUE",
                   help="extra / overriding dmpo-finetune option (repeatable), e.g. --dmpo-arg=--actor_lr=1e-4")
    p.add_argument("--skip-gaussian", action="store_true", help="no Gaussian-PPO baseline")
    p.add_argument("--overwrite", action="store_true", help="delete --out first if it exists")
    p.add_argument("--quick", action="store_true", help=f"tiny smoke-test sizes {QUICK}")
    args = p.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    from lerobot_dmpo.envs.tasks import get_task

    spec = get_task(args.task)
    out = prepare_output_dir(args.out, args.overwrite)
    t_total = time.perf_counter()
    times: dict[str, float] = {}
    eval_seed = held_out_seed(args.seed)  # what dmpo-finetune evaluates on
    command = "python examples/benchmarks/finetune_evidence.py " + " ".join(sys.argv[1:] if argv is None else argv)

    # 1. demonstrations
    data = out / "data"
    times["record"] = run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}",
                                  f"--n_episodes={args.demos}", f"--seed={args.seed}", "--only_success=true",
                                  "--progress=false"],
                              out / "logs" / "record.log", threads=args.threads)
    record_info = json.loads((data / "meta" / "dmpo_record.json").read_text())

    # 2. BC with lerobot-train
    bc_dir = out / "bc"
    times["bc_train"], bc_ckpt = lerobot_train(data, bc_dir, steps=args.bc_steps, batch_size=args.bc_batch_size,
                                               seed=args.seed, log=out / "logs" / "bc_train.log",
                                               threads=args.threads, log_freq=max(1, args.bc_steps // 10))

    # 3. BC evaluated by lerobot-eval
    bc_lerobot = lerobot_eval(bc_ckpt, suite=spec.suite, task=args.task, n_episodes=args.eval_episodes,
                              seed=eval_seed, out=out / "eval_bc", log=out / "logs" / "eval_bc.log",
                              threads=args.threads)
    times["eval_bc"] = bc_lerobot["seconds"]
    print(f"  BC lerobot-eval success {bc_lerobot['success_rate']:.1%}", flush=True)

    # 4. PPO fine-tuning with dmpo-finetune (its initial evaluation is the deterministic BC number)
    ppo_dir = out / "dmpo_ppo"
    opts = {**DMPO_DEFAULTS, "eval_episodes": args.eval_episodes}
    steps_per_batch = int(opts["env_steps_per_batch"])
    for a in args.dmpo_arg:
        if a.startswith("--env_steps_per_batch="):
            steps_per_batch = int(a.split("=", 1)[1])
    opts["eval_every"] = max(1, round(args.eval_every_steps / steps_per_batch))
    opts["save_every"] = 0
    dmpo_args = [f"--{k}={v}" for k, v in opts.items()] + list(args.dmpo_arg)
    times["dmpo_finetune"] = run_logged([
        "dmpo-finetune", f"--checkpoint={bc_ckpt}", f"--task={args.task}", f"--output_dir={ppo_dir}",
        f"--total_env_steps={args.ppo_env_steps}", f"--seed={args.seed}", f"--torch_threads={args.threads}",
        "--progress=false", *dmpo_args,
    ], out / "logs" / "dmpo_finetune.log", threads=args.threads)
    summary = json.loads((ppo_dir / "summary.json").read_text())
    dmpo_rows = read_jsonl(ppo_dir / "metrics.jsonl")
    ft_ckpt = Path(summary["checkpoint"])
    n = args.eval_episodes
    bc_det = rate_with_ci(round(summary["initial_eval"]["eval_success"] * n), n)
    ppo_det = rate_with_ci(round(summary["final_eval"]["eval_success"] * n), n)

    # 5. fine-tuned checkpoint evaluated by lerobot-eval
    ppo_lerobot = lerobot_eval(ft_ckpt, suite=spec.suite, task=args.task, n_episodes=n, seed=eval_seed,
                               out=out / "eval_dmpo_ppo", log=out / "logs" / "eval_dmpo_ppo.log",
                               threads=args.threads)
    times["eval_dmpo_ppo"] = ppo_lerobot["seconds"]
    print(f"  BC+PPO lerobot-eval success {ppo_lerobot['success_rate']:.1%}", flush=True)

    # 6. Gaussian PPO from scratch, same task / reward / budget / evaluation episodes
    gauss_rows: list[dict] = []
    gauss = {"success_rate": float("nan"), "successes": 0, "n_episodes": 0, "ci95": (0.0, 1.0), "env_steps": 0,
             "seconds": 0.0}
    if not args.skip_gaussian:
        print("$ Gaussian PPO from scratch (in process)", flush=True)
        g = gaussian_ppo(args.task, args.ppo_env_steps, eval_every_steps=args.eval_every_steps, eval_episodes=n,
                         seed=args.seed, out=out / "gaussian_ppo", threads=args.threads)
        gauss = {**rate_with_ci(g["successes"], n), "env_steps": g["env_steps"], "seconds": g["seconds"]}
        times["gaussian_ppo"] = g["seconds"]
        gauss_rows = read_jsonl(out / "gaussian_ppo" / "metrics.jsonl")
    times["total"] = time.perf_counter() - t_total

    res = {
        "command": command, "args": vars(args), "eval_seed": eval_seed, "record": {
            k: record_info.get(k) for k in ("n_episodes_attempted", "n_episodes_kept", "n_frames",
                                            "expert_success_rate")},
        "bc_lerobot": bc_lerobot, "bc_deterministic": bc_det, "ppo_lerobot": ppo_lerobot,
        "ppo_deterministic": ppo_det, "ppo_env_steps": summary["env_steps"], "gaussian": gauss,
        "dmpo_args": dmpo_args, "times": times, "bc_checkpoint": str(bc_ckpt), "ppo_checkpoint": str(ft_ckpt),
    }
    plot(out / "evidence.png", args.task, dmpo_rows, gauss_rows, bc_lerobot, ppo_lerobot, n, args.demos)
    (out / "evidence.json").write_text(json.dumps(res, indent=2, default=str))
    report = write_report(out, args, res)
    print(report.read_text())
    print(f"report: {report}\nplot:   {out / 'evidence.png'}")
    return res


if __name__ == "__main__":
    main()
