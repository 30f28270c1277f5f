"""DMPO beside the systems it is compared with, in one framework: BC and PPO fine-tuning, side by side.

Same recorded demonstrations and ``lerobot-train`` budget for every generator (one network class, one
encoder, one normalisation; only ``--policy.generator`` and its options change):

=============  ===========================================================  ===========================
method         BC checkpoint (``lerobot-train --policy.type=dmpo ...``)     fine-tuning (``dmpo-finetune``)
=============  ===========================================================  ===========================
DMPO           defaults + InfoNCE-L2 dispersive, sampled with 1 and 4 steps   ``--algo=dmpo``
flow matching  ``generator=flow_matching``, 10 Euler steps                    ``--algo=fpo`` (FPO)
diffusion      ``generator=diffusion``, no dispersive; DDIM-10 and DDPM-100   ``--algo=dppo`` (DPPO, DDIM-10)
D2PPO          ``generator=diffusion`` + dispersive on the early block        ``--algo=dppo``
Gaussian PPO   none (TorchRL ``ProbabilisticActor`` + ``TanhNormal`` from scratch, same env-step budget)
=============  ===========================================================  ===========================

Every success rate is on held-out env seeds (BC: ``lerobot-eval`` from seed + 1,000,000, checked
against the recording; fine-tuning: ``dmpo-finetune``'s evaluation from ``held_out_seed(seed)``, the
``e ~ N(0, I)`` score that ``lerobot-eval`` would give). Latency is measured in this process, batch 1,
one thread, every checkpoint on the same input. Writes ``results.json``, ``results.md`` and
``compare_<task>.png`` under ``--out/<task>`` and prints the tables; finished steps are reused.

    .venv/bin/python examples/benchmarks/compare.py --task FetchPickAndPlace-v4 --ft-seeds 0,1
    .venv/bin/python examples/benchmarks/compare.py --task PickCube-v1 --ft-env-steps 0   # BC only
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmarks (latency, finetune_evidence)

from lerobot_dmpo import reporting  # noqa: E402

BC_METHODS: dict[str, list[str]] = {
    "dmpo": ["--policy.dispersive_variant=infonce_l2"],  # the paper's DMPO (the package default has it off)
    "flow": ["--policy.generator=flow_matching", "--policy.num_inference_steps=10"],
    # the published rows sample (and DPPO fine-tunes) deterministic DDIM-10; the package default is DDPM-10 now
    "diffusion": ["--policy.generator=diffusion", "--policy.num_inference_steps=10",
                  "--policy.diffusion_sampler=ddim", "--policy.dispersive_variant=none"],
    "d2ppo": ["--policy.generator=diffusion", "--policy.num_inference_steps=10", "--policy.diffusion_sampler=ddim",
              "--policy.dispersive_variant=infonce_l2", "--policy.dispersive_layer=early"],
}
# (label, BC method, lerobot-eval overrides, NFE)
BC_CELLS: list[tuple[str, str, list[str], int]] = [
    ("DMPO 1 step", "dmpo", ["--policy.num_inference_steps=1"], 1),
    ("DMPO 4 steps", "dmpo", ["--policy.num_inference_steps=4"], 4),
    ("flow matching, 10 Euler", "flow", [], 10),
    ("diffusion DDIM-10", "diffusion", [], 10),
    ("diffusion DDPM-100", "diffusion", ["--policy.diffusion_sampler=ddpm", "--policy.num_inference_steps=100"], 100),
    ("D2PPO BC (diffusion + dispersive), DDIM-10", "d2ppo", [], 10),
]
# name -> (label, BC method or None for from-scratch, dmpo-finetune --algo)
FT_METHODS: dict[str, tuple[str, str | None, str]] = {
    "dmpo": ("DMPO", "dmpo", "dmpo"),
    "dppo": ("DPPO", "diffusion", "dppo"),
    "d2ppo": ("D2PPO", "d2ppo", "dppo"),
    "fpo": ("FPO", "flow", "fpo"),
    "gaussian": ("Gaussian PPO (scratch)", None, "gaussian"),
}


def _sampler_args(cell_args: list[str], nfe: int) -> dict:
    out = {"num_inference_steps": nfe}
    for a in cell_args:
        if a.startswith("--policy.diffusion_sampler="):
            out["diffusion_sampler"] = a.split("=", 1)[1]
    return out


def latency_and_size(cells: dict[str, tuple[Path, dict]], rounds: int = 40) -> dict[str, dict]:
    """Median ms per chunk (batch 1, one thread) of ``predict_action_chunk`` and the parameter count of
    every ``label -> (checkpoint, config overrides)``, timed side by side: ``latency.py``'s interleaved
    rounds (every round calls every cell, in a rotated order), so load from other processes hits all
    cells alike. About 2,000 network evaluations per cell, and at least 20 calls."""
    import torch
    from latency import Method, run_interleaved

    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    torch.set_num_threads(1)
    methods = []
    for label, (ckpt, overrides) in cells.items():
        policy = DMPOPolicy.from_pretrained(str(ckpt)).eval()
        for k, v in overrides.items():
            setattr(policy.config, k, v)
        obs = {k: torch.zeros(1, *ft.shape) for k, ft in policy.config.input_features.items()
               if k in policy.model.input_keys}
        nfe = policy.config.num_inference_steps

        def call(policy=policy, obs=obs):
            with torch.no_grad():
                policy.predict_action_chunk(obs)

        methods.append(Method(label, call, sum(p.numel() for p in policy.model.parameters()), nfe,
                              repeats=max(20, min(200, 2000 // nfe)), warmup=10))
    run_interleaved(methods, rounds, desc="latency", progress=False)
    return {m.name: {"ms_per_chunk": m.stats()["median_ms"], "params": m.params} for m in methods}


def bc_stage(args, data: Path, out: Path) -> tuple[dict, dict]:
    from lerobot_dmpo.envs import get_task

    suite = get_task(args.task).suite
    ckpts, train_s = {}, {}
    for name, extra in BC_METHODS.items():
        run_dir = out / f"bc_{name}"
        ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"
        meta = run_dir / "train_seconds.json"
        if not ckpt.exists():
            if run_dir.exists():
                shutil.rmtree(run_dir)
            seconds, ckpt = reporting.lerobot_train(data, run_dir, steps=args.bc_steps, batch_size=args.batch_size,
                                                    seed=0, log=out / "logs" / f"train_{name}.log", threads=1,
                                                    extra_args=extra)
            meta.write_text(json.dumps({"seconds": seconds}))
        ckpts[name], train_s[name] = ckpt, json.loads(meta.read_text())["seconds"]
    lats = latency_and_size({label: (ckpts[method], _sampler_args(eval_args, nfe))
                             for label, method, eval_args, nfe in BC_CELLS})
    rows = {}
    for label, method, eval_args, nfe in BC_CELLS:
        tag = f"{method}_k{nfe}" + ("_ddpm" if "--policy.diffusion_sampler=ddpm" in eval_args else "")
        ev_dir = out / f"eval_{tag}"
        if (ev_dir / "eval_info.json").exists():
            info = reporting.read_eval_info(ev_dir)
        else:
            info = reporting.lerobot_eval(ckpts[method], suite=suite, task=args.task, n_episodes=args.eval_episodes,
                                          seed=reporting.held_out_seed(0), out=ev_dir,
                                          log=out / "logs" / f"eval_{tag}.log", threads=1, extra_args=eval_args)
        seeds = reporting.check_held_out(data, ev_dir)
        lat = lats[label]
        rows[label] = {"method": method, "nfe": nfe, "successes": info["successes"], "n": info["n_episodes"],
                       "success_rate": info["success_rate"], "ci95": info["ci95"], "seeds": seeds,
                       "train_s": train_s[method], **lat}
        print(f"{label:45s} {info['success_rate']:.0%}  {lat['ms_per_chunk']:.2f} ms", flush=True)
    return ckpts, rows


def ft_stage(args, ckpts: dict | None, out: Path, *, collect_only: bool = False) -> dict:
    """Run the selected fine-tuning runs (``--ft-methods`` x ``--ft-seeds``), then collect every finished
    run in ``out`` (also those of other invocations, e.g. another seed run in parallel)."""
    seeds = [int(s) for s in args.ft_seeds.split(",")]
    selected = [] if collect_only else args.ft_methods.split(",")
    unknown = [m for m in selected if m not in FT_METHODS]
    if unknown:
        raise SystemExit(f"unknown --ft-methods {unknown}; choose from {list(FT_METHODS)}")
    runs: dict[str, list[dict]] = {}
    for name, (label, method, algo) in FT_METHODS.items():
        for seed in range(max(seeds) + 10):
            run_dir = out / f"ft_{algo}_{method or 'scratch'}_s{seed}"
            metrics = run_dir / "metrics.jsonl"
            done = (run_dir / "summary.json").exists() or (run_dir / "done.json").exists()
            if not done and (name not in selected or seed not in seeds):
                continue
            if not done:
                if run_dir.exists():
                    shutil.rmtree(run_dir)
                if algo == "gaussian":
                    _gaussian(args, run_dir, seed)
                else:
                    reporting.run_logged([
                        "dmpo-finetune", f"--algo={algo}", f"--checkpoint={ckpts[method]}", f"--task={args.task}",
                        f"--output_dir={run_dir}", f"--seed={seed}", f"--total_env_steps={args.ft_env_steps}",
                        f"--eval_every={args.ft_eval_every}", f"--eval_episodes={args.ft_eval_episodes}",
                        "--save_every=0", "--progress=false", *args.ft_args.split(),
                        *(args.dppo_args.split() if algo == "dppo" else []),
                    ], out / "logs" / f"ft_{algo}_{method}_s{seed}.log", threads=1)
            rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
            runs.setdefault(label, []).append({"seed": seed, "rows": rows})
    return runs


def _gaussian(args, run_dir: Path, seed: int) -> None:
    from finetune_evidence import gaussian_ppo

    eval_every = args.ft_eval_every * 2048  # dmpo-finetune evaluates every ft_eval_every batches of 2048 steps
    res = gaussian_ppo(args.task, args.ft_env_steps, eval_every_steps=eval_every, eval_episodes=args.ft_eval_episodes,
                       seed=seed, out=run_dir, threads=1)
    (run_dir / "done.json").write_text(json.dumps(res, default=str))


def _train_fps(runs: list[dict]) -> float | None:
    """Mean env steps per second of the iterations that trained the actor (``dmpo-finetune``'s ``fps``)."""
    rows = [row for r in runs for row in r["rows"] if "fps" in row]
    vals = [row["fps"] for row in rows if row.get("actor_trained")] or [row["fps"] for row in rows]
    return statistics.mean(vals) if vals else None


def _split_ms(runs: list[dict]) -> tuple[float, float] | None:
    """Milliseconds per env step spent in collection (env steps + acting) and in the update (GAE + PPO
    epochs), summed over the iterations that trained the actor (``dmpo-finetune``'s ``collect_s`` /
    ``update_s``); ``None`` for runs that predate those keys."""
    steps = collect = update = 0.0
    for r in runs:
        prev = 0
        for row in r["rows"]:
            if "collect_s" in row and row.get("actor_trained"):
                steps += row["env_steps"] - prev
                collect, update = collect + row["collect_s"], update + row["update_s"]
            prev = row.get("env_steps", prev)
    return (1000 * collect / steps, 1000 * update / steps) if steps else None


def _score(row: dict) -> float | None:
    return row.get("eval_sampled_success", row.get("eval_success"))


def write(out: Path, args, bc: dict, ft: dict) -> None:
    lines = [f"# {args.task}: DMPO and the methods it is compared with", "",
             f"{args.demos} demonstrations (env seeds 0-{args.demos - 1}); every method's BC: `lerobot-train` "
             f"{args.bc_steps} steps x batch {args.batch_size}, seed 0, one CPU thread. BC success: `lerobot-eval`, "
             f"{args.eval_episodes} episodes on held-out env seeds {reporting.held_out_seed(0)}-"
             f"{reporting.held_out_seed(0) + args.eval_episodes - 1}; latency: batch 1, one thread, median of 20-200 calls "
             "per method, all methods interleaved in one process (compare within the table). "
             "95% Wilson intervals.", "",
             "| method | success | 95% CI | NFE | ms / chunk | parameters | BC train wall |",
             "|---|---:|---|---:|---:|---:|---:|"]
    for label, r in bc.items():
        lines.append(f"| {label} | {r['success_rate']:.0%} | [{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}] | {r['nfe']} | "
                     f"{r['ms_per_chunk']:.2f} | {r['params'] / 1e6:.2f} M | {r['train_s'] / 60:.1f} min |")
    if ft:
        seeds = sorted({r["seed"] for rs in ft.values() for r in rs})
        lines += ["", f"Fine-tuning: `dmpo-finetune --algo=...` from the BC checkpoints above (Gaussian PPO from "
                  f"scratch), {args.ft_env_steps} env steps per run, training seeds {seeds} (runs per method in the "
                  f"table); options `{args.ft_args}` "
                  f"(DPPO also `{args.dppo_args}`). Success: {args.ft_eval_episodes} held-out episodes per "
                  "evaluation (training seed s: env seeds held_out_seed(s) = s + 1,000,000 onwards; the training "
                  "envs use seeds s, s + 1, ...), the score `lerobot-eval` gives (e ~ N(0, I), no exploration noise; "
                  "Gaussian: its mean action). Pooled over seeds.", "",
                  "| method | before | after | 95% CI (after) | env steps | wall (s), evaluations included | "
                  "env steps / s while training |",
                  "|---|---:|---:|---|---:|---:|---:|"]
        for label, runs in ft.items():
            label = f"{label} ({len(runs)} run{'s' if len(runs) > 1 else ''})"
            n = args.ft_eval_episodes
            first = [_score(r["rows"][0]) for r in runs]
            last_rows = [[row for row in r["rows"] if _score(row) is not None][-1] for r in runs]
            succ = sum(round(_score(row) * n) for row in last_rows)
            lo, hi = reporting.wilson_interval(succ, n * len(runs))
            wall = statistics.mean(row.get("wall_s", float("nan")) for row in last_rows)
            steps = statistics.mean(row["env_steps"] for row in last_rows)
            fps = _train_fps(runs)
            lines.append(f"| {label} | {statistics.mean(first):.0%} | {succ / (n * len(runs)):.0%} | "
                         f"[{lo:.0%}, {hi:.0%}] | {steps:.0f} | {wall:.0f} | "
                         f"{f'{fps:.0f}' if fps else '-'} |")
        rate = {k: _train_fps(ft[k]) for k in ("DMPO", "DPPO") if k in ft}
        if len(rate) == 2 and None not in rate.values():
            lines += ["", "Wall-clock per env step while fine-tuning (collection + PPO update, evaluations excluded; "
                      f"mean over iterations and seeds, same machine, same run of this script): DMPO "
                      f"{1000 / rate['DMPO']:.2f} ms, DPPO (10 DDIM steps) {1000 / rate['DPPO']:.2f} ms: DMPO is "
                      f"**{rate['DMPO'] / rate['DPPO']:.1f}x** faster per env step."]
            split = {k: _split_ms(ft[k]) for k in ("DMPO", "DPPO")}
            if None not in split.values():
                (dc, du), (pc, pu) = split["DMPO"], split["DPPO"]
                lines += [f"Of that, collection (simulation + acting) DMPO {dc:.2f} ms vs DPPO {pc:.2f} ms "
                          f"({pc / dc:.1f}x), update (GAE + PPO epochs) DMPO {du:.2f} ms vs DPPO {pu:.2f} ms "
                          f"({pu / du:.1f}x) per env step."]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"bc": bc, "ft": ft}, indent=1, default=str))
    print("\n".join(lines))
    if ft:
        plot(out / f"compare_{args.task}.png", args, ft)


def plot(path: Path, args, ft: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=120)
    n = args.ft_eval_episodes
    for label, runs in ft.items():
        for ax, xkey in zip(axes, ("env_steps", "wall_s"), strict=True):
            # the k-th evaluation of every seed is pooled into one point at their mean x (seeds evaluate
            # after slightly different env-step counts, since episodes end at different times)
            evals = [[(row[xkey], _score(row)) for row in r["rows"] if _score(row) is not None and xkey in row]
                     for r in runs]
            pooled = [[e[k] for e in evals if k < len(e)] for k in range(max(map(len, evals), default=0))]
            xs = [statistics.mean(x for x, _ in pts) for pts in pooled]
            ys = [statistics.mean(y for _, y in pts) for pts in pooled]
            ci = [reporting.wilson_interval(round(y * n * len(pts)), n * len(pts))
                  for y, pts in zip(ys, pooled, strict=True)]
            line, = ax.plot(xs, ys, marker="o", ms=3, label=f"{label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
            ax.fill_between(xs, [c[0] for c in ci], [c[1] for c in ci], color=line.get_color(), alpha=0.15)
    axes[0].set(xlabel="env steps", ylabel="held-out success", ylim=(-0.02, 1.02))
    axes[1].set(xlabel="wall-clock (s, one CPU thread)", ylim=(-0.02, 1.02))
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle(f"{args.task}: fine-tuning from the same demonstrations (held-out success, pooled 95% CI)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchPickAndPlace-v4")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--data", default=None, help="an existing dmpo-record dataset of these demos (default: record)")
    p.add_argument("--bc-steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--ft-env-steps", type=int, default=100_000, help="0: BC only")
    p.add_argument("--ft-seeds", default="0")
    p.add_argument("--ft-methods", default=",".join(FT_METHODS), help=f"subset of {','.join(FT_METHODS)}")
    p.add_argument("--ft-eval-every", type=int, default=10, help="dmpo-finetune iterations between evaluations")
    p.add_argument("--ft-eval-episodes", type=int, default=50)
    p.add_argument("--ft-args", default="--num_envs=16 --env_steps_per_batch=2048 --actor_lr=5e-6 --bc_coeff=0.0",
                   help="dmpo-finetune options shared by every algorithm")
    p.add_argument("--dppo-args", default="--dppo_min_std=0.1", help="extra dmpo-finetune options for DPPO/D2PPO")
    p.add_argument("--out", default="outputs/benchmarks/compare")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the tables and plot from the finished runs on disk (pass the options of those runs)")
    args = p.parse_args()
    out = Path(args.out).resolve() / args.task
    (out / "logs").mkdir(parents=True, exist_ok=True)
    if args.report_only:
        res = json.loads((out / "results.json").read_text())
        write(out, args, res["bc"], ft_stage(args, None, out, collect_only=True))  # every finished run on disk
        return
    data = Path(args.data).resolve() if args.data else out / "data"
    if not data.exists():
        reporting.run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}", f"--n_episodes={args.demos}",
                              "--seed=0", "--only_success=true"], out / "logs" / "record.log", threads=1)
    ckpts, bc = bc_stage(args, data, out)
    ft = ft_stage(args, ckpts, out) if args.ft_env_steps > 0 else {}
    write(out, args, bc, ft)


if __name__ == "__main__":
    main()
