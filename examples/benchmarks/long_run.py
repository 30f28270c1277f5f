"""A long run at the defaults: 10,000 ``lerobot-train`` steps and 200 ``dmpo-finetune`` iterations,
checked for NaN / inf and for bounded gradient norms (and, on the way, a BC learning curve).

BC: ``lerobot-train --policy.type=dmpo`` with every policy default on FetchPickAndPlace-v4 (100
recorded demos, batch 64), a checkpoint every 2,000 steps; each one is evaluated by ``lerobot-eval``
with one step on held-out env seeds (from 1,000,000), the last also with four. The loss and the
pre-clipping gradient norm (``grdn``) of every logged step are read from the log.

PPO: ``dmpo-finetune`` from the last BC checkpoint with every PPO default except the batch per
iteration (8 envs x 512 env steps instead of 16 x 2048, so 200 iterations fit in CPU-minutes) and
the evaluation cadence; every metrics row is checked for finite values, and the actor's gradient
norm before clipping (``actor_grad_norm``) is summarised.

Writes ``long_run.json``, ``long_run.md`` and ``long_run.png`` under ``--out``; exits non-zero on
a NaN / inf anywhere (log, metrics or final weights).

    .venv/bin/python examples/benchmarks/long_run.py --out outputs/benchmarks/long_run
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from lerobot_dmpo import reporting

TASK, SUITE = "FetchPickAndPlace-v4", "gymnasium_robotics"


def _finite_weights(path: Path) -> bool:
    import torch
    from safetensors.torch import load_file

    return all(bool(torch.isfinite(v).all()) for v in load_file(path).values() if v.is_floating_point())


def _summary(values: list[float]) -> dict[str, float]:
    finite = [v for v in values if math.isfinite(v)]
    return {"n": len(values), "non_finite": len(values) - len(finite), "max": max(finite, default=float("nan")),
            "median": sorted(finite)[len(finite) // 2] if finite else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="outputs/benchmarks/long_run")
    ap.add_argument("--data", default=None, help="a recorded FetchPickAndPlace-v4 dataset (default: record 100)")
    ap.add_argument("--bc-steps", type=int, default=10_000)
    ap.add_argument("--save-freq", type=int, default=2_000)
    ap.add_argument("--curve-episodes", type=int, default=50)
    ap.add_argument("--ppo-iterations", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    out = Path(args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    results_file = out / "long_run.json"
    results = json.loads(results_file.read_text()) if results_file.is_file() else {}

    def save() -> None:
        results_file.write_text(json.dumps(results, indent=2))

    data = Path(args.data).resolve() if args.data else out / "data"
    if not data.exists():
        from lerobot_dmpo.envs.record import record_dataset

        record_dataset(TASK, data, 100, seed=0, only_success=True)

    # ---------------------------------------------------------------- BC
    bc_dir = out / "bc"
    if "bc" not in results:
        seconds, _ = reporting.lerobot_train(data, bc_dir, steps=args.bc_steps, batch_size=64, seed=0,
                                             log=out / "logs" / "bc.log", threads=args.threads, log_freq=100,
                                             save_freq=args.save_freq)
        rows = reporting.parse_train_log((out / "logs" / "bc.log").read_text(errors="replace"))
        results["bc"] = {"seconds": seconds, "steps": args.bc_steps, "loss": _summary([r["loss"] for r in rows]),
                         "grad_norm": _summary([r["grdn"] for r in rows if "grdn" in r]),
                         "log": [{k: r[k] for k in ("step", "loss", "grdn") if k in r} for r in rows]}
        save()
    curve = results.setdefault("curve", {})
    ckpts = sorted((bc_dir / "checkpoints").glob("[0-9]*"))
    for ck in ckpts:
        step = int(ck.name)
        for k in ((1, 4) if ck == ckpts[-1] else (1,)):
            key = f"{step}_k{k}"
            if key in curve:
                continue
            n = args.curve_episodes if ck != ckpts[-1] else 100
            ev = out / f"eval_{key}"
            info = reporting.lerobot_eval(ck / "pretrained_model", suite=SUITE, task=TASK, n_episodes=n,
                                          seed=reporting.held_out_seed(0), out=ev, log=out / "logs" / f"eval_{key}.log",
                                          threads=args.threads, extra_args=[f"--policy.num_inference_steps={k}"])
            reporting.check_held_out(data, ev)
            curve[key] = {"step": step, "k": k, "successes": info["successes"], "episodes": info["n_episodes"],
                          "ci": info["ci95"], "seconds": info["seconds"]}
            save()
    bc_final = ckpts[-1] / "pretrained_model"
    results["bc"]["final_weights_finite"] = _finite_weights(bc_final / "model.safetensors")

    # ---------------------------------------------------------------- PPO
    ppo_dir = out / "ppo"
    if "ppo" not in results:
        iters, per_batch, envs = args.ppo_iterations, 512, 8
        seconds = reporting.run_logged([
            "dmpo-finetune", f"--checkpoint={bc_final}", f"--task={TASK}", f"--output_dir={ppo_dir}",
            f"--num_envs={envs}", f"--env_steps_per_batch={per_batch}", f"--total_env_steps={iters * per_batch}",
            "--eval_every=25", "--eval_episodes=20", "--save_every=50", "--progress=false", "--seed=0",
        ], out / "logs" / "ppo.log", threads=args.threads)
        rows = [json.loads(line) for line in (ppo_dir / "metrics.jsonl").read_text().splitlines()]
        train = [r for r in rows if "epochs" in r]
        non_finite = [(r["iteration"], k) for r in rows for k, v in r.items()
                      if isinstance(v, float) and not math.isfinite(v)]
        evals = [r for r in rows if "eval_success" in r]
        results["ppo"] = {
            "seconds": seconds, "iterations": len(train), "env_steps": rows[-1]["env_steps"],
            "env_steps_per_batch": per_batch, "num_envs": envs, "non_finite_values": non_finite,
            "actor_grad_norm": _summary([r["actor_grad_norm"] for r in train if "actor_grad_norm" in r]),
            "approx_kl": _summary([r["approx_kl"] for r in train if "approx_kl" in r]),
            "early_stops": sum(bool(r["early_stop"]) for r in train),
            "eval": [{k: r[k] for k in ("env_steps", "eval_success", "eval_sampled_success")} for r in evals],
            "final_weights_finite": _finite_weights(ppo_dir / "checkpoints" / "last" / "pretrained_model"
                                                    / "model.safetensors"),
        }
        save()
    text = write_report(results, out)
    print(text)
    bad = (results["bc"]["loss"]["non_finite"] or results["bc"]["grad_norm"]["non_finite"]
           or not results["bc"]["final_weights_finite"] or results["ppo"]["non_finite_values"]
           or not results["ppo"]["final_weights_finite"])
    if bad:
        raise SystemExit("NaN / inf found in the long run; see long_run.json")


def write_report(results: dict, out: Path) -> str:
    bc, ppo, curve = results["bc"], results["ppo"], results["curve"]
    lines = [
        "| run | length | wall | non-finite values | gradient norm before clipping (median / max) | final weights |",
        "|---|---|---|---|---|---|",
        f"| `lerobot-train` defaults | {bc['steps']} steps x 64 | {bc['seconds'] / 60:.0f} min | "
        f"{bc['loss']['non_finite'] + bc['grad_norm']['non_finite']} of {bc['loss']['n']} logged steps | "
        f"{bc['grad_norm']['median']:.3g} / {bc['grad_norm']['max']:.3g} (clipped at 10) | "
        f"{'finite' if bc['final_weights_finite'] else 'NON-FINITE'} |",
        f"| `dmpo-finetune` defaults ({ppo['num_envs']} envs x {ppo['env_steps_per_batch']} env steps per "
        f"iteration) | {ppo['iterations']} iterations, {ppo['env_steps']} env steps | {ppo['seconds'] / 60:.0f} min | "
        f"{len(ppo['non_finite_values'])} | {ppo['actor_grad_norm']['median']:.3g} / "
        f"{ppo['actor_grad_norm']['max']:.3g} (clipped at 1) | "
        f"{'finite' if ppo['final_weights_finite'] else 'NON-FINITE'} |",
        "",
        "| BC step | 1-step success (held-out seeds) | 4-step success |",
        "|---|---|---|",
    ]
    steps = sorted({v["step"] for v in curve.values()})
    for s in steps:
        cells = []
        for k in (1, 4):
            c = curve.get(f"{s}_k{k}")
            cells.append("" if c is None else f"{100 * c['successes'] / c['episodes']:.0f}% "
                         f"[{100 * c['ci'][0]:.0f}, {100 * c['ci'][1]:.0f}] (n={c['episodes']})")
        lines.append(f"| {s} | {cells[0]} | {cells[1]} |")
    lines += ["", "| PPO env steps | eval success (e = 0) | eval success (sampled e, as lerobot-eval) |", "|---|---|---|"]
    for e in ppo["eval"]:
        lines.append(f"| {e['env_steps']} | {100 * e['eval_success']:.0f}% | {100 * e['eval_sampled_success']:.0f}% |")
    text = "\n".join(lines) + "\n"
    (out / "long_run.md").write_text(text)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for k, marker in ((1, "o"), (4, "s")):
        pts = [curve[f"{s}_k{k}"] for s in steps if f"{s}_k{k}" in curve]
        if not pts:
            continue
        x = [c["step"] for c in pts]
        y = [100 * c["successes"] / c["episodes"] for c in pts]
        err = [[v - 100 * c["ci"][0] for v, c in zip(y, pts, strict=True)],
               [100 * c["ci"][1] - v for v, c in zip(y, pts, strict=True)]]
        ax.errorbar(x, y, yerr=err, marker=marker, capsize=3, label=f"{k} step{'s' if k > 1 else ''}")
    ax.set(xlabel="lerobot-train steps (batch 64)", ylabel="held-out success (%, Wilson 95% CI)", ylim=(0, 100),
           title=f"{TASK}: DMPO defaults, BC learning curve")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "long_run.png")
    plt.close(fig)
    return text


if __name__ == "__main__":
    main()
