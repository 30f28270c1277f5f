"""Which sampler a ``diffusion`` checkpoint should act with at 10 steps: one real checkpoint per task,
evaluated with ``lerobot-eval`` on the same held-out env seeds with each sampler (paired, exact McNemar
against deterministic DDIM).

    python examples/benchmarks/diffusion_sampler.py --task FetchPickAndPlace-v4 --suite gymnasium_robotics
    python examples/benchmarks/diffusion_sampler.py --task PickCube-v1 --suite maniskill --no-ddpm100

Recipe: ``dmpo-record`` 100 successful demonstrations (env seeds 0-99), ``lerobot-train
--policy.generator=diffusion`` 3,000 steps x 64 (seed 0, one thread), then ``lerobot-eval`` on env seeds
1,000,000 + i with DDIM-10 (eta 0 and 1), DDPM-10 and, as the reference, DDPM-100 on the first 50 seeds.
Resumable: each finished step is kept under ``--out`` and skipped when the command runs again.
``results.json`` there holds every episode; ``docs/diffusion_sampler.md`` reports it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_dmpo import reporting

SAMPLERS = {
    "ddim10_eta0": ["--policy.diffusion_sampler=ddim", "--policy.ddim_eta=0", "--policy.num_inference_steps=10"],
    "ddim10_eta1": ["--policy.diffusion_sampler=ddim", "--policy.ddim_eta=1", "--policy.num_inference_steps=10"],
    "ddpm10": ["--policy.diffusion_sampler=ddpm", "--policy.num_inference_steps=10"],
    "ddpm100": ["--policy.diffusion_sampler=ddpm", "--policy.num_inference_steps=100"],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--suite", required=True, help="maniskill | gymnasium_robotics (lerobot-eval --env.type)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--ddpm100", action=argparse.BooleanOptionalAction, default=True,
                   help="also the DDPM-100 reference (10x the network calls, on at most 50 episodes)")
    p.add_argument("--out", type=Path, default=None, help="default: outputs/benchmarks/diffusion_sampler/<task>")
    args = p.parse_args()
    out = args.out or Path("outputs/benchmarks/diffusion_sampler") / args.task
    data, train, logs = out / "data", out / "train", out / "logs"
    if not data.exists():
        reporting.run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}", "--n_episodes=100",
                              "--seed=0", "--only_success=true"], logs / "record.log", threads=1)
    ckpt = train / "checkpoints" / "last" / "pretrained_model"
    if not ckpt.exists():
        reporting.lerobot_train(data, train, steps=args.steps, batch_size=64, seed=0, log=logs / "train.log",
                                threads=1, extra_args=["--policy.generator=diffusion"])
    samplers = {k: v for k, v in SAMPLERS.items() if args.ddpm100 or k != "ddpm100"}
    res: dict = {"task": args.task, "held_out": {}}
    for name, extra in samplers.items():
        ev = out / f"eval_{name}"
        if not (ev / "eval_info.json").exists():
            n = args.episodes if name != "ddpm100" else min(args.episodes, 50)
            reporting.lerobot_eval(ckpt, suite=args.suite, task=args.task, n_episodes=n, seed=1_000_000, out=ev,
                                   log=logs / f"eval_{name}.log", threads=1, extra_args=extra)
        res["held_out"][name] = reporting.check_held_out(data, ev)  # raises if a seed was a demo's
        info = reporting.read_eval_info(ev)
        succ = info["episode_successes"]
        lo, hi = reporting.wilson_interval(sum(succ), len(succ))
        res[name] = {"n": len(succ), "successes": sum(succ), "pc": 100 * sum(succ) / len(succ),
                     "ci95": [100 * lo, 100 * hi], "per_episode": succ,
                     "seeds": [min(info["env_seeds"]), max(info["env_seeds"])]}
    for name in [s for s in samplers if s != "ddim10_eta0"]:
        mine = res[name]["per_episode"]
        base = res["ddim10_eta0"]["per_episode"][: len(mine)]  # paired: the same env seeds
        only_mine = sum(m and not b for m, b in zip(mine, base, strict=True))
        only_base = sum(b and not m for m, b in zip(mine, base, strict=True))
        res[name]["mcnemar_p_vs_ddim10_eta0"] = reporting.mcnemar_exact(only_mine, only_base)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    for name in samplers:
        r = res[name]
        p_txt = f", p = {r['mcnemar_p_vs_ddim10_eta0']:.2g}" if "mcnemar_p_vs_ddim10_eta0" in r else ""
        print(f"{args.task} {name}: {r['successes']}/{r['n']} = {r['pc']:.0f}% "
              f"[{r['ci95'][0]:.0f}, {r['ci95'][1]:.0f}]{p_txt}")


if __name__ == "__main__":
    main()
