#!/usr/bin/env python
"""A diffusion baseline trained to its plateau, beside DMPO, on one task and one set of demonstrations.

LeRobot's built-in ``diffusion`` (DDPM training with 100 noising steps, epsilon prediction, the cosine
``squaredcos_cap_v2`` schedule, a FiLM-conditioned 1-D UNet) with Diffusion Policy's chunking for
low-dimensional tasks (2 observation frames, horizon 16, 8 executed actions; ``tasks.train_flags``)
is trained once for ``--steps`` with a checkpoint every ``--save-every`` steps; every checkpoint is
evaluated with DDIM-10 on held-out env seeds, the last one also with DDPM-100. So one run gives the
learning curve (success and training loss vs steps: where it plateaus) and the point at DMPO's
training wall-clock. The DMPO rows come from a ``bc_study.py`` run of the same task (same recording:
``dmpo-record`` with the same seed), read from its ``results.json``.

    .venv/bin/python examples/benchmarks/diffusion_baseline.py --task PickCube-v1 --steps 12000 --save-every 3000

The state-only dataset reaches LeRobot's diffusion as in ``tasks.py`` (``observation.environment_state``
= ``observation.state``). Latency: median ms of ``predict_action_chunk`` at batch 1, one thread, DMPO
and diffusion loaded in this process and timed interleaved. Writes ``results.json``, ``results.md``,
``diffusion_curve_<task>.png`` (success) and ``diffusion_loss_<task>.png`` (training loss) under
``--out/<task>``.

The lr is tuned by runs that differ in ``--lr`` only (each with its own ``--out``; two at a time on two
cores), compared afterwards without running anything:

    .venv/bin/python examples/benchmarks/diffusion_baseline.py --task FetchPickAndPlace-v4 --steps 9000 \\
        --lr 3e-4 --out outputs/benchmarks/diffusion_lr3e-4
    .venv/bin/python examples/benchmarks/diffusion_baseline.py --task FetchPickAndPlace-v4 --lr-sweep \\
        outputs/benchmarks/diffusion_baseline outputs/benchmarks/diffusion_lr3e-4 outputs/benchmarks/diffusion_lr1e-3 \\
        --out outputs/benchmarks/diffusion_lr_sweep
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bc_study  # noqa: E402  (the same held-out evaluation as the BC study)
import latency  # noqa: E402  (its parameter count)
import tasks as task_bench  # noqa: E402  (the same diffusion flags and env-state dataset as tasks.py)

from lerobot_dmpo import reporting  # noqa: E402


def _train(args, data: Path, out: Path) -> tuple[Path, str]:
    run = out / f"diffusion_lr{args.lr:g}_{args.steps}"
    log = out / "logs" / f"train_{run.name}.log"
    if not (run / "checkpoints" / "last" / "pretrained_model").exists():
        if run.exists():
            import shutil

            shutil.rmtree(run)
        reporting.lerobot_train(data, run, steps=args.steps, batch_size=args.batch_size, seed=args.train_seed,
                                log=log, threads=1, policy=task_bench.train_flags("diffusion"),
                                extra_args=[f"--policy.optimizer_lr={args.lr}"], save_freq=args.save_every,
                                log_freq=_log_freq(args))
    return run, log.read_text(errors="replace")


def _log_freq(args) -> int:
    return max(1, args.save_every // 10)


def loss_curve(rows: list[dict], log_freq: int) -> list[tuple[int, float]]:
    """(step, loss) of every ``lerobot-train`` log line. The step is counted from the line's position:
    the log prints it rounded (``step:2K``), so it cannot tell 1,800 from 2,100; each line's loss is
    LeRobot's average over the ``log_freq`` steps before it."""
    return [((i + 1) * log_freq, r["loss"]) for i, r in enumerate(rows) if "loss" in r]


def window_loss(curve: list[tuple[int, float]], end: int, width: int) -> float | None:
    """Mean training loss over the steps ``(end - width, end]`` (None when no log line falls there)."""
    vals = [v for s, v in curve if end - width < s <= end]
    return sum(vals) / len(vals) if vals else None


def _eval(args, ckpt: Path, out_dir: Path, data: Path, extra: list[str]) -> dict:
    return bc_study.evaluate(args, data, ckpt, out_dir, ["--env.state_as_env_state=true", *extra])


def _latency(paths: dict[str, tuple[Path, list[str]]], obs: dict, repeats: int) -> dict[str, float]:
    """Median ms per chunk of every checkpoint (batch 1, one thread), timed round-robin."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    torch.set_num_threads(1)
    policies = {}
    for name, (path, overrides) in paths.items():
        cfg = PreTrainedConfig.from_pretrained(path)
        for k, v in overrides:
            setattr(cfg, k, v)
        pol = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval()
        policies[name] = pol
    times: dict[str, list[float]] = {n: [] for n in policies}
    with torch.inference_mode():
        for _ in range(repeats):
            for name, pol in policies.items():
                pol.reset()
                n = pol.config.n_obs_steps  # one frame repeated: the start of an episode, for both policies
                batch = {k: v[:, None].expand(-1, n, *v.shape[1:]) for k, v in obs.items()
                         if k in pol.config.input_features}
                t0 = time.perf_counter()
                pol.predict_action_chunk(batch)
                times[name].append(1e3 * (time.perf_counter() - t0))
    # the network that acts (dmpo also holds its EMA copy and the trained weights: count one of them)
    params = {n: latency.count_params(getattr(pol, "inference_model", pol)) for n, pol in policies.items()}
    return {n: {"ms": statistics.median(t[2:]), "params": params[n]} for n, t in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PickCube-v1")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--steps", type=int, default=12000)
    p.add_argument("--save-every", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4, help="Adam lr (LeRobot's and Diffusion Policy's 1e-4)")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="recording seed (evaluation: seed + 1,000,000)")
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--ddpm-final", action=argparse.BooleanOptionalAction, default=True,
                   help="also evaluate the last checkpoint with DDPM-100")
    p.add_argument("--eval-action-steps", default="",
                   help="also evaluate the last checkpoint (DDIM-10) executing K actions of each chunk instead of "
                        "8, for each K of this comma-separated list (1: re-plan at every env step)")
    p.add_argument("--bc-study", default="outputs/benchmarks/bc_study",
                   help="bc_study.py --out of the same task (its data/ and results.json: the DMPO rows)")
    p.add_argument("--dmpo-variant", default=None,
                   help="bc_study variant shown beside diffusion (default: rec_no_dispersive, the package defaults; "
                        "with --report-only: the variant of the results.json)")
    p.add_argument("--out", default="outputs/benchmarks/diffusion_baseline")
    p.add_argument("--latency-repeats", type=int, default=30)
    p.add_argument("--report-only", action="store_true",
                   help="rewrite results.md and the plots from the results.json in --out, run nothing (with "
                        "--lr-sweep and no folders: the sweep's report from its lr_sweep.json)")
    p.add_argument("--lr-sweep", nargs="*", default=None, metavar="OUT",
                   help="run nothing: compare finished runs of different --lr (each folder is one run's --out) "
                        "in --out/<task>/lr_sweep.{json,md} and diffusion_lr_sweep_<task>.png")
    args = p.parse_args()
    if args.save_every < 1 or args.steps % args.save_every:
        p.error("--steps must be a multiple of --save-every")
    try:
        args.eval_action_steps = [int(k) for k in args.eval_action_steps.split(",") if k.strip()]
    except ValueError:
        p.error(f"--eval-action-steps takes comma-separated integers, got {args.eval_action_steps!r}")
    # LeRobot's diffusion executes at most horizon - n_obs_steps + 1 actions of a chunk
    shape = task_bench.DIFFUSION_SHAPE
    most = shape["horizon"] - shape["n_obs_steps"] + 1
    if any(not 1 <= k <= most for k in args.eval_action_steps):
        p.error(f"--eval-action-steps must lie in 1..{most} (horizon {shape['horizon']}, {shape['n_obs_steps']} "
                f"observation frames), got {args.eval_action_steps}")
    if args.lr_sweep is not None:
        out = Path(args.out).resolve() / args.task
        if args.lr_sweep:
            sweep = collect_lr_sweep(args.task, [Path(o).resolve() for o in args.lr_sweep])
            out.mkdir(parents=True, exist_ok=True)
            (out / "lr_sweep.json").write_text(json.dumps(sweep, indent=2, default=str))
        elif not args.report_only:
            p.error("--lr-sweep needs the --out folders of the runs to compare (or --report-only)")
        else:
            sweep = json.loads((out / "lr_sweep.json").read_text())
        write_lr_sweep_report(out, sweep)
        return
    if args.report_only:
        out = Path(args.out).resolve() / args.task
        res = json.loads((out / "results.json").read_text())
        if args.dmpo_variant not in (None, res["args"]["dmpo_variant"]):  # the DMPO rows of another bc_study variant
            res["dmpo"] = _dmpo_rows(Path(args.bc_study).resolve() / args.task, args.dmpo_variant)
            res["args"]["dmpo_variant"] = args.dmpo_variant
            (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
        write_report(out, argparse.Namespace(**res["args"]), res)  # the sizes of the run, not of this command
        return

    args.dmpo_variant = args.dmpo_variant or "rec_no_dispersive"
    study = Path(args.bc_study).resolve() / args.task
    # read (and an unknown --dmpo-variant refused) before hours of training, not after them
    dmpo_rows = _dmpo_rows(study, args.dmpo_variant) if (study / "results.json").exists() else []
    out = Path(args.out).resolve() / args.task
    (out / "logs").mkdir(parents=True, exist_ok=True)
    data = study / "data"
    if not data.exists():
        reporting.run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}", f"--n_episodes={args.demos}",
                              f"--seed={args.seed}", "--only_success=true"], out / "logs" / "record.log", threads=1)
    env_args = argparse.Namespace(out=out)
    env_data = task_bench.ensure_env_state_dataset(args.task, data, env_args)

    run, log = _train(args, env_data, out)
    losses = loss_curve(reporting.parse_train_log(log), _log_freq(args))
    curve = []
    for step in range(args.save_every, args.steps + 1, args.save_every):
        ckpt = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        info = _eval(args, ckpt, out / f"eval_{run.name}_{step}_ddim10", data, [])
        curve.append({"step": step, "ddim10": info, "loss": window_loss(losses, step, args.save_every)})
        print(f"diffusion step {step:6d}  DDIM-10 {info['success_rate']:.0%}", flush=True)
    final = run / "checkpoints" / "last" / "pretrained_model"
    ddpm = None
    if args.ddpm_final:
        ddpm = _eval(args, final, out / f"eval_{run.name}_{args.steps}_ddpm100", data,
                     ["--policy.noise_scheduler_type=DDPM", "--policy.num_inference_steps=100"])
        print(f"diffusion step {args.steps:6d}  DDPM-100 {ddpm['success_rate']:.0%}", flush=True)

    # the same checkpoint re-planning more often: how much of the gap is open-loop execution of 8 actions
    action_steps = {}
    for k in args.eval_action_steps:
        action_steps[str(k)] = _eval(args, final, out / f"eval_{run.name}_{args.steps}_ddim10_act{k}", data,
                                     [f"--policy.n_action_steps={k}"])
        print(f"diffusion step {args.steps:6d}  DDIM-10, executing {k} of each chunk "
              f"{action_steps[str(k)]['success_rate']:.0%}", flush=True)

    train_cpu = reporting.cpu_seconds(log)

    # latency side by side on one real observation (with its history) of the dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{env_data.name}", root=env_data)
    frame = ds[len(ds) // 2]
    obs = {k: v[None].float() for k, v in frame.items() if k.startswith("observation.")}
    lat_paths = {"diffusion DDIM-10": (final, []), "diffusion DDPM-100": (final, [("noise_scheduler_type", "DDPM"),
                                                                                ("num_inference_steps", 100)])}
    # bc_study's folder (training seed 0) of the variant's largest budget still on disk: every budget is the
    # same network, so any of them times DMPO
    dckpts = [study / f"{args.dmpo_variant}_{steps}" / "checkpoints" / "last" / "pretrained_model"
              for steps in sorted({r["train_steps"] for r in dmpo_rows}, reverse=True)]
    dckpt = next((c for c in dckpts if (c / "config.json").exists()), None)
    if dckpt is not None:
        lat_paths["DMPO 1 step"] = (dckpt, [("num_inference_steps", 1)])
        lat_paths["DMPO 4 steps"] = (dckpt, [("num_inference_steps", 4)])
    elif dmpo_rows:
        print(f"no {args.dmpo_variant} checkpoint left under {study}: the DMPO rows get no latency", flush=True)
    lat = _latency(lat_paths, obs, args.latency_repeats)

    res = {"task": args.task, "args": vars(args), "curve": curve, "loss_curve": losses, "ddpm100_final": ddpm,
           "action_steps": action_steps, "train_cpu_s": train_cpu,
           "latency": lat, "dmpo": dmpo_rows, "train_flags": task_bench.train_flags("diffusion")}
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    write_report(out, args, res)


def _dmpo_rows(study: Path, variant: str) -> list[dict]:
    """The rows of one variant in a ``bc_study.py`` results.json (an error names the variants it has)."""
    rows = json.loads((study / "results.json").read_text())
    mine = [r for r in rows if r["variant"] == variant]
    if not mine:
        raise SystemExit(f"--dmpo-variant {variant!r} is not in {study / 'results.json'}; it has "
                         f"{sorted({r['variant'] for r in rows})}")
    return mine


# what runs must share to be compared by their lr alone
SWEEP_SIZES = ("steps", "save_every", "batch_size", "demos", "seed", "train_seed", "eval_episodes")


def collect_lr_sweep(task: str, outs: list[Path]) -> dict:
    """The runs of one task that differ only in ``--lr``, from each folder's ``<task>/results.json``."""
    runs = []
    for o in outs:
        f = o / task / "results.json"
        if not f.exists():
            raise SystemExit(f"--lr-sweep: {f} does not exist (run diffusion_baseline.py --task {task} --out {o})")
        runs.append(json.loads(f.read_text()))
    if len(runs) < 2:
        raise SystemExit("--lr-sweep compares at least two runs")
    for key in SWEEP_SIZES:
        vals = sorted({r["args"][key] for r in runs})
        if len(vals) > 1:
            raise SystemExit(f"--lr-sweep: the runs differ in {key} ({vals}); an lr sweep compares runs that "
                             "differ in --lr only")
    lrs = [r["args"]["lr"] for r in runs]
    if len(set(lrs)) < len(lrs):
        raise SystemExit(f"--lr-sweep: two runs have the same lr ({sorted(lrs)})")
    keep = ("curve", "loss_curve", "ddpm100_final", "train_cpu_s")
    return {"task": task, "args": {k: runs[0]["args"][k] for k in SWEEP_SIZES},
            "train_flags": runs[0]["train_flags"],
            "runs": sorted(({"lr": r["args"]["lr"], **{k: r.get(k) for k in keep}} for r in runs),
                           key=lambda r: r["lr"])}


def write_lr_sweep_report(out: Path, sweep: dict) -> None:
    """Table (success and training loss at every checkpoint, per lr) and two plots of one lr sweep."""
    a, task = sweep["args"], sweep["task"]
    n, seed0 = a["eval_episodes"], reporting.held_out_seed(a["seed"])
    runs = sweep["runs"]
    top = max(r["curve"][-1]["ddim10"]["success_rate"] for r in runs)
    best = [r for r in runs if r["curve"][-1]["ddim10"]["success_rate"] == top]  # ties: all of them
    lines = [f"# LeRobot diffusion on {task}: Adam lr sweep ({a['steps']} steps each)", "",
             f"{a['demos']} demonstrations (recording env seeds {a['seed']}-{a['seed'] + a['demos'] - 1}); "
             f"every success rate over {n} `lerobot-eval` episodes on held-out env seeds {seed0}-{seed0 + n - 1}, "
             f"95% Wilson intervals; batch {a['batch_size']}, training seed {a['train_seed']}, one torch thread. "
             f"Each lr is its own run of `lerobot-train {' '.join(sweep['train_flags'])} --policy.optimizer_lr=LR` "
             f"(LeRobot's cosine schedule with its warm-up, so every run decays its lr to 0 at step {a['steps']}); "
             "the training loss is the mean of the log lines over the "
             f"{a['save_every']} steps before each checkpoint.", "",
             "| lr | steps | training loss | change | DDIM-10 success | DDPM-100 success | train CPU |",
             "|---:|---:|---:|---:|---|---|---:|"]
    for r in runs:
        for c, loss, change in _loss_cells(r["curve"]):
            last = c is r["curve"][-1]
            ddpm = _cell(r["ddpm100_final"]) if last and r.get("ddpm100_final") else "-"
            cpu = f"{r['train_cpu_s'] / 60:.1f} min" if last and r.get("train_cpu_s") else ""
            ddim = _cell(c["ddim10"])
            if last and r in best:
                ddim = f"**{ddim}**"
            lines.append(f"| {r['lr']:g} | {c['step']} | {loss} | {change} | {ddim} | {ddpm} | {cpu} |")
    names = " and ".join(f"{r['lr']:g}" for r in best)
    lines += ["", f"Highest DDIM-10 success at step {a['steps']}: lr {names}{' (tied)' if len(best) > 1 else ''}."]
    (out / "lr_sweep.md").write_text("\n".join(lines) + "\n")
    reporting.plot_curves(out / f"diffusion_lr_sweep_{task}.png",
                          {f"lr {r['lr']:g}": ([c["step"] for c in r["curve"]],
                                               [c["ddim10"]["success_rate"] for c in r["curve"]]) for r in runs},
                          xlabel="lerobot-train steps", ylabel=f"DDIM-10 success ({n} held-out episodes)",
                          title=f"{task}: LeRobot diffusion, lr sweep")
    reporting.plot_curves(out / f"diffusion_lr_sweep_loss_{task}.png",
                          {f"lr {r['lr']:g}": ([s for s, _ in r["loss_curve"]], [v for _, v in r["loss_curve"]])
                           for r in runs if r.get("loss_curve")},
                          xlabel="lerobot-train steps", ylabel="training loss (log scale)", logy=True,
                          title=f"{task}: LeRobot diffusion training loss, lr sweep")
    print("\n".join(lines))


def _loss_cells(curve: list[dict]):
    """Each checkpoint of a learning curve with its loss cell and the change against the previous window."""
    prev = None
    for c in curve:
        loss = f"{c['loss']:.4f}" if c["loss"] is not None else "-"
        change = f"{c['loss'] / prev - 1:+.0%}" if c["loss"] is not None and prev else "-"
        prev = c["loss"]
        yield c, loss, change


def _cell(info: dict) -> str:
    lo, hi = info["ci95"]
    return f"{info['success_rate']:.0%} [{lo:.0%}, {hi:.0%}]"


def write_report(out: Path, args, res: dict) -> None:
    n = args.eval_episodes
    seed0 = reporting.held_out_seed(args.seed)
    lat = res["latency"]
    lines = [f"# LeRobot diffusion ({args.steps} training steps) beside DMPO on {args.task}", "",
             f"{args.demos} demonstrations (recording env seeds {args.seed}-{args.seed + args.demos - 1}); every "
             f"success rate over {n} `lerobot-eval` episodes on held-out env seeds {seed0}-{seed0 + n - 1}, 95% "
             f"Wilson intervals; batch {args.batch_size}, one torch thread.", "",
             f"LeRobot `diffusion`: `lerobot-train {' '.join(res['train_flags'])} --policy.optimizer_lr={args.lr:g}`"
             f" (train CPU {res['train_cpu_s'] / 60:.1f} min for {args.steps} steps)." if res["train_cpu_s"] else "",
             "", f"Training loss: mean of the log lines over the {args.save_every} steps before each checkpoint "
             "(the change against the previous checkpoint's window says whether it has flattened).", "",
             "| steps | training loss | change | DDIM-10 success |", "|---:|---:|---:|---|"]
    for c, loss, change in _loss_cells(res["curve"]):
        lines.append(f"| {c['step']} | {loss} | {change} | {_cell(c['ddim10'])} |")
    if res["train_cpu_s"] and res["dmpo"]:
        per_step = res["train_cpu_s"] / args.steps
        top = max((r for r in res["dmpo"] if r.get("train_cpu_s")), key=lambda r: r["train_steps"], default=None)
        if top:
            lines += ["", f"Train CPU per step: diffusion {per_step:.2f} s, DMPO ({args.dmpo_variant}, "
                      f"{top['train_steps']} steps) {top['train_cpu_s'] / top['train_steps']:.2f} s; in DMPO's "
                      f"{top['train_cpu_s'] / 60:.1f} CPU-min diffusion trains about "
                      f"{top['train_cpu_s'] / per_step:.0f} steps."]
    lines += ["", "| method | success | NFE | ms / chunk | parameters | training |", "|---|---|---:|---:|---:|---|"]
    for r in sorted(res["dmpo"], key=lambda r: (r["train_steps"], r.get("train_seed", 0))):
        cpu = f"{r['train_cpu_s'] / 60:.1f} CPU-min" if r.get("train_cpu_s") else "-"
        cells = [(f"DMPO {k} step{'s' * (k > 1)}", k, r[f"{k}-step"]) for k in (1, 4)]
        # the same checkpoint acting with ACT's temporal ensemble (re-plans at every env step)
        cells += [(f"DMPO {k} step{'s' * (k > 1)}, temporal ensemble", k, r["eval_variants"][v])
                  for k, v in ((1, "ensemble_0.01"), (4, "ensemble_0.01_4steps")) if v in r.get("eval_variants", {})]
        for name, k, info in cells:
            m = lat.get(name.split(",")[0], {})
            lines.append(f"| {name} ({args.dmpo_variant}, seed {r.get('train_seed', 0)}) | {_cell(info)} | "
                         f"{k} | {m.get('ms', float('nan')):.2f} | {m.get('params', 0) / 1e6:.2f}M | "
                         f"{r['train_steps']} steps, {cpu} |")
    cpu = f"{res['train_cpu_s'] / 60:.1f} CPU-min" if res["train_cpu_s"] else "-"
    last = res["curve"][-1]
    for name, info, nfe in (("diffusion DDIM-10", last["ddim10"], 10), ("diffusion DDPM-100", res["ddpm100_final"], 100)):
        if info is None:
            continue
        m = lat[name]
        lines.append(f"| {name} | {_cell(info)} | {nfe} | {m['ms']:.2f} | {m['params'] / 1e6:.2f}M | "
                     f"{args.steps} steps, {cpu} |")
    if res.get("action_steps"):
        shape = task_bench.DIFFUSION_SHAPE
        lines += ["", f"The last checkpoint (step {args.steps}) executing fewer actions of each "
                  f"{shape['horizon']}-action chunk before it re-plans (`lerobot-eval --policy.n_action_steps=K`; "
                  "DDIM-10, so 10 network evaluations every K env steps):", "",
                  "| actions executed per chunk | DDIM-10 success |", "|---:|---|",
                  f"| {shape['n_action_steps']} (trained with) | {_cell(last['ddim10'])} |"]
        lines += [f"| {k} | {_cell(info)} |" for k, info in sorted(res["action_steps"].items(), key=lambda kv: -int(kv[0]))]
    if any("ensemble_0.01" in r.get("eval_variants", {}) for r in res["dmpo"]):
        lines += ["", "Temporal ensemble: the same checkpoint under `lerobot-eval --policy.n_action_steps=1 "
                  "--policy.temporal_ensemble_coeff=0.01` (one chunk per env step, so NFE and ms per env step are "
                  "those per chunk); the other rows run one chunk per `n_action_steps` env steps."]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    series = {"diffusion DDIM-10": ([c["step"] for c in res["curve"]],
                                    [c["ddim10"]["success_rate"] for c in res["curve"]])}
    # DMPO: the mean over training seeds at each budget (chunks, and the temporal ensemble where measured)
    for label, pick in ((f"DMPO 1 step ({args.dmpo_variant})", lambda r: r["1-step"]),
                        (f"DMPO 1 step, temporal ensemble ({args.dmpo_variant})",
                         lambda r: r.get("eval_variants", {}).get("ensemble_0.01"))):
        by_steps: dict[int, list[float]] = {}
        for r in res["dmpo"]:
            if pick(r) is not None:
                by_steps.setdefault(r["train_steps"], []).append(pick(r)["success_rate"])
        if by_steps:
            xs = sorted(by_steps)
            series[label] = (xs, [statistics.mean(by_steps[x]) for x in xs])
    reporting.plot_curves(out / f"diffusion_curve_{args.task}.png", series,
                          xlabel="lerobot-train steps", ylabel=f"success ({n} held-out episodes)",
                          title=f"{args.task}: LeRobot diffusion learning curve")
    if res.get("loss_curve"):
        steps = [s for s, _ in res["loss_curve"]]
        vals = [v for _, v in res["loss_curve"]]
        reporting.plot_curves(out / f"diffusion_loss_{args.task}.png", {"training loss": (steps, vals)},
                              xlabel="lerobot-train steps", ylabel="loss (log scale)", logy=True,
                              title=f"{args.task}: LeRobot diffusion training loss")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
