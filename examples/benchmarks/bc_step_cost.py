"""Cost of one BC step: the generators side by side in one process, and the installed stacks.

Without ``--venv`` (``make bench-bc-step``): one BC step (forward + backward + grad-norm clip + optimiser
step + EMA, as lerobot-train's ``update_policy``) of MeanFlow with the JVP and the finite-difference
target (each as computed now, on the rows with ``r != t`` only, and as before, on the whole batch),
plain flow matching and this package's diffusion generator on the same DMPO network, and LeRobot's
``diffusion`` policy at its default UNet and at DMPO's parameter count; at each ``--batch-sizes``, all
interleaved in one process with one torch thread (only ratios within one run mean something). A floor
row times one no-grad forward of the velocity network over the batch (what the finite-difference
target adds at least); ``--compile`` adds rows with the velocity network ``torch.compile``'d::

    .venv/bin/python examples/benchmarks/bc_step_cost.py --compile --out examples/benchmarks/results/bc_step_cost
    .venv/bin/python examples/benchmarks/bc_step_cost.py --quick      # smoke run (a few minutes)

With ``--venv``: the cost of one ``lerobot-train --policy.type=dmpo`` step (update + data loading) per
installed stack. Runs the same training (dataset, batch, steps, seed, one torch thread) with the ``lerobot-train`` of
each given virtual environment, one after the other, and prints the medians of LeRobot's own
``updt_s`` and ``data_s`` log fields (the first logged interval, with warm-up, is dropped)::

    .venv/bin/python examples/benchmarks/bc_step_cost.py --dataset outputs/benchmarks/bc_study/PickCube-v1/data \\
        --venv lerobot-0.6.1=/tmp/venv061 --venv lerobot-0.7.1=.venv

A venv with another LeRobot needs this package installed in it (``pip install -e .`` at a commit
that supports that LeRobot).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.autograd.forward_ad as fwAD
from packaging.version import Version

from lerobot_dmpo import reporting

sys.path.insert(0, str(Path(__file__).resolve().parent))
import latency  # noqa: E402  (the builders, the interleaved timer and the training step)


def measure(venv: Path, dataset: Path, steps: int, batch: int, log_freq: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(venv / "bin" / "lerobot-train"), "--policy.type=dmpo", "--policy.device=cpu",
               "--policy.push_to_hub=false", "--dataset.repo_id=local/cost", f"--dataset.root={dataset}",
               f"--output_dir={Path(tmp) / 'run'}", f"--steps={steps}", f"--batch_size={batch}",
               f"--save_freq={steps}", f"--log_freq={log_freq}", "--num_workers=0", "--seed=0"]
        version = subprocess.run([str(venv / "bin" / "python"), "-c", "import lerobot; print(lerobot.__version__)"],
                                 capture_output=True, text=True, check=True).stdout.strip()
        # the logging switch changed between versions: turn off whichever exists
        cmd.append("--trackio.enable=false" if Version(version) >= Version("0.7") else "--wandb.enable=false")
        proc = subprocess.run(cmd, env=reporting.cli_env(1), capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
        rows = reporting.parse_train_log(proc.stdout + proc.stderr)[1:]
    if not rows:
        raise RuntimeError("no log lines parsed; use more --steps")
    upd = statistics.median(r["updt_s"] for r in rows)
    data = statistics.median(r["data_s"] for r in rows)
    return {"lerobot": version, "updt_s": upd, "data_s": data, "step_s": upd + data, "n_logs": len(rows)}


# -- the generators in one process ----------------------------------------------------------------


@contextmanager
def _patched(obj, name: str, value) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _forward_ad_jvp(func, primals, tangents, has_aux=False):
    """``torch.func.jvp``'s contract with ``torch.autograd.forward_ad`` dual numbers instead."""
    with fwAD.dual_level():
        out = func(*(fwAD.make_dual(p, t) for p, t in zip(primals, tangents, strict=True)))
        out, aux = out if has_aux else (out, None)
        primal, tangent = fwAD.unpack_dual(out)
    return (primal, tangent, aux) if has_aux else (primal, tangent)


def _whole_batch(step: Callable[[dict], None], jvp=None) -> Callable[[dict], None]:
    """``step`` with the MeanFlow target on the whole batch, as before the row-wise path: the loss gets
    ``u_fn`` with the conditioning closed over (``torch.func.jvp`` / both shifts on every row); with
    ``jvp``, that function in place of ``torch.func.jvp``."""
    from lerobot_dmpo import modeling_dmpo

    rowwise = modeling_dmpo.meanflow_loss

    def whole_batch_loss(u_fn, action, cfg, *, cond, **kw):
        return rowwise(lambda z, t, r: u_fn(z, t, r, cond), action, cfg, **kw)

    def run(batch: dict) -> None:
        with _patched(modeling_dmpo, "meanflow_loss", whole_batch_loss), \
                _patched(torch.func, "jvp", jvp or torch.func.jvp):
            step(batch)
    return run


def matched_unet_width(args, target: int) -> tuple[int, ...]:
    """LeRobot diffusion ``down_dims = (w, 2w, 4w)`` (its default's shape) whose policy has the parameter
    count closest to ``target``; ``w`` a multiple of 8 (GroupNorm's 8 groups)."""
    best = None
    for w in range(8, 513, 8):
        dims = (w, 2 * w, 4 * w)
        n = latency.count_params(latency.build_diffusion(argparse.Namespace(**{**vars(args), "diffusion_down_dims": dims}),
                                                         "DDPM", 100))
        if best is None or abs(n - target) < abs(best[1] - target):
            best = (dims, n)
        if n > target:
            break
    return best[0]


def generator_methods(args) -> tuple[list[latency.Method], dict]:
    gen = torch.Generator().manual_seed(args.seed)
    batches = {}
    for b in args.batch_sizes:
        state = torch.randn(b, args.n_obs_steps, args.state_dim, generator=gen)
        batches[b] = {"observation.state": state, "observation.environment_state": state,
                      "action": torch.rand(b, args.horizon, args.action_dim, generator=gen) * 2 - 1,
                      "action_is_pad": torch.zeros(b, args.horizon, dtype=torch.bool)}
    dmpo_variants = [
        ("MeanFlow, JVP target: tangent pass on the r != t rows", {}, None),
        ("MeanFlow, JVP target, whole batch, torch.func.jvp (before)", {}, "func"),
        ("MeanFlow, JVP target, whole batch, torch.autograd.forward_ad", {}, "forward_ad"),
        ("MeanFlow, finite-difference target on the r != t rows", {"target_method": "finite_difference"}, None),
        ("MeanFlow, finite-difference target, whole batch (before)", {"target_method": "finite_difference"}, "func"),
        ("flow matching", {"generator": "flow_matching"}, None),
        ("this package's diffusion generator (DDPM loss)", {"generator": "diffusion"}, None),
    ]
    if args.compile:
        dmpo_variants += [("flow matching, velocity net torch.compile'd", {"generator": "flow_matching"}, "compile"),
                          ("MeanFlow, JVP target: tangent pass, velocity net torch.compile'd (dynamic)", {}, "compile")]
    entries = []  # (name, params, step(batch), repeats, warmup)
    info: dict = {}
    for name, kw, how in dmpo_variants:
        policy = latency.build_dmpo(args, **kw).train()
        if how == "compile":
            t0 = time.perf_counter()
            policy.model.velocity = torch.compile(policy.model.velocity, dynamic=True)
            latency.train_step(policy)(batches[args.batch_sizes[0]])  # compiles (the first step)
            info.setdefault("compile_s", {})[name] = time.perf_counter() - t0
        step = latency.train_step(policy)
        if how in ("func", "forward_ad"):
            step = _whole_batch(step, _forward_ad_jvp if how == "forward_ad" else None)
        entries.append((name, latency.count_params(policy.model), step, args.repeats, args.warmup))
        if kw == {} and how is None:
            net_params = latency.count_params(policy.model.encoder, policy.model.velocity)
            net, cond_dim = policy.model.velocity, policy.model.encoder.out_dim

            def floor(batch, net=net, cond_dim=cond_dim):  # what the finite-difference target adds at least
                with torch.no_grad():
                    b = batch["action"].shape[0]
                    net(batch["action"], torch.ones(b), torch.zeros(b), torch.zeros(b, cond_dim))
            entries.append(("floor: one no-grad forward of the velocity net over the batch", net_params, floor,
                            args.repeats, args.warmup))
    info["dmpo_network_params"] = net_params
    if not args.skip_diffusion:
        dims = matched_unet_width(args, net_params)
        for label, down_dims, repeats in (("default UNet", args.diffusion_down_dims, args.diffusion_repeats),
                                          ("UNet at DMPO's parameter count", dims, args.repeats)):
            policy = latency.build_diffusion(argparse.Namespace(**{**vars(args), "diffusion_down_dims": down_dims}),
                                             "DDPM", 100).train()
            entries.append((f"LeRobot diffusion, {label} (down_dims {','.join(map(str, down_dims))})",
                            latency.count_params(policy), latency.train_step(policy), repeats, min(args.warmup, 1)))
            info.setdefault("lerobot_diffusion_down_dims", []).append(list(down_dims))
    methods = []
    for b in args.batch_sizes:
        for name, params, step, repeats, warmup in entries:
            methods.append(latency.Method(name, lambda step=step, batch=batches[b]: step(batch), params, "-", repeats,
                                          warmup, note=str(b)))
    return methods, info


def round_medians(m: latency.Method, rounds: int) -> list[float | None]:
    """The median time of each interleaving round (None where the method had no call in it)."""
    out, i = [], 0
    for j in range(rounds):
        n = latency.spread(m.repeats, rounds, j)
        out.append(statistics.median(m.times_ms[i:i + n]) if n else None)
        i += n
    return out


def generator_table(methods: list[latency.Method], batch: int, rounds: int) -> tuple[str, list[dict]]:
    rows = [m for m in methods if m.note == str(batch)]
    fm_method = next(m for m in rows if m.name == "flow matching")
    fm, fm_rounds = fm_method.stats()["median_ms"], round_medians(fm_method, rounds)
    lines = ["| method | params | n | median ms/step | p90 ms/step | samples/s | time / flow matching | per round |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    out = []
    for m in rows:
        s = m.stats()
        per_round = [x / f for x, f in zip(round_medians(m, rounds), fm_rounds, strict=True) if x is not None]
        r = {"method": m.name, "batch": batch, "params": m.params, **s, "samples_per_s": batch / s["median_ms"] * 1e3,
             "ratio_vs_flow_matching": s["median_ms"] / fm, "ratio_per_round": per_round, "times_ms": m.times_ms}
        out.append(r)
        lo, hi = min(per_round), max(per_round)
        lines.append(f"| {m.name} | {latency.fmt_params(m.params)} | {s['n']} | {latency.fmt_ms(s['median_ms'])} | "
                     f"{latency.fmt_ms(s['p90_ms'])} | {r['samples_per_s']:.0f} | {latency.fmt_ratio(r['ratio_vs_flow_matching'])} "
                     f"| {latency.fmt_ratio(lo)}-{latency.fmt_ratio(hi)} |")
    return "\n".join(lines), out


def run_generators(args) -> None:
    if args.compile:  # compile from scratch, as a fresh training run would without a warm cache
        with tempfile.TemporaryDirectory(prefix="bc_step_cost_inductor_") as cache:
            os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
            return _run_generators(args)
    return _run_generators(args)


def _run_generators(args) -> None:
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(args.seed)
    meta = {"command": latency.rel_command(), "torch": torch.__version__, "lerobot": __import__("lerobot").__version__,
            "threads": torch.get_num_threads(), "cpu": reporting.cpu_model(), "logical_cpus": os.cpu_count(),
            "loadavg_start": list(os.getloadavg()), "quick": args.quick}
    methods, info = generator_methods(args)
    latency.run_interleaved(methods, args.rounds, desc="bc step", progress=not args.no_progress)
    meta["loadavg_end"] = list(os.getloadavg())
    lines = [
        "# BC step cost of each generator", "",
        f"- command: `{meta['command']}`",
        f"- torch {meta['torch']}, lerobot {meta['lerobot']}, {meta['threads']} torch thread(s), CPU: {meta['cpu']} "
        f"({meta['logical_cpus']} logical CPUs) shared with other jobs: load average "
        f"{' / '.join(f'{x:.2f}' for x in meta['loadavg_start'])} at start, "
        f"{' / '.join(f'{x:.2f}' for x in meta['loadavg_end'])} at end (1 / 5 / 15 min). Absolute times move "
        "with that load; the methods are interleaved (every round runs each), so compare ratios within a table.",
        f"- observation.state {args.state_dim} x n_obs_steps {args.n_obs_steps}, action {args.action_dim} x horizon "
        f"{args.horizon}, float32; DMPO rows: the package's defaults (dispersive loss off, flow_ratio 0.5) on one "
        f"network ({latency.fmt_params(info['dmpo_network_params'])} encoder + velocity parameters). One step = "
        "forward + backward + grad-norm clip + optimiser step (+ DMPO's EMA update), as lerobot-train's update_policy.",
        f"- 'per round': the lowest and highest ratio of the {args.rounds} interleaving rounds' medians (the spread).",
    ]
    if "compile_s" in info:
        lines.append("- torch.compile (a fresh inductor cache): " + "; ".join(
            f"{k}: {v:.0f} s to compile (the first step)" for k, v in info["compile_s"].items()))
    if args.quick:
        lines.append("- **--quick smoke run**: few repeats, shrunken default UNet; the numbers are not a benchmark.")
    result = {"meta": meta, "info": info, "rows": []}
    for b in args.batch_sizes:
        table, rows = generator_table(methods, b, args.rounds)
        lines += ["", f"## Batch {b}", "", table]
        result["rows"] += rows
    text = "\n".join(lines) + "\n"
    print(text, flush=True)
    if args.out is not None:
        stem = args.out.with_suffix("") if args.out.suffix in (".md", ".json") else args.out
        stem.parent.mkdir(parents=True, exist_ok=True)
        stem.with_name(stem.name + ".md").write_text(text)
        stem.with_name(stem.name + ".json").write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {stem}.md and {stem}.json", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--venv", action="append", default=None,
                   help="NAME=PATH of a virtual environment: compare lerobot-train of each (needs --dataset)")
    p.add_argument("--dataset", type=Path, help="with --venv: the LeRobot dataset to train on")
    p.add_argument("--steps", type=int, default=600, help="with --venv: training steps")
    p.add_argument("--batch-size", type=int, default=64, help="with --venv: the batch size")
    p.add_argument("--log-freq", type=int, default=100, help="with --venv: LeRobot's log interval")
    g = p.add_argument_group("generators in one process (without --venv)")
    g.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    g.add_argument("--threads", type=int, default=1)
    g.add_argument("--repeats", type=int, default=None, help="timed steps per method and batch [default 60; --quick 3]")
    g.add_argument("--diffusion-repeats", type=int, default=None,
                   help="timed steps of LeRobot's default (~253M-parameter) diffusion per batch [default 3; --quick 1]")
    g.add_argument("--rounds", type=int, default=None, help="interleaving rounds [default 6; --quick 1]")
    g.add_argument("--warmup", type=int, default=3)
    g.add_argument("--state-dim", type=int, default=42)
    g.add_argument("--action-dim", type=int, default=4)
    g.add_argument("--horizon", type=int, default=16, help="a multiple of 8 (LeRobot's 3-level UNet)")
    g.add_argument("--n-obs-steps", type=int, default=2)
    g.add_argument("--n-action-steps", type=int, default=8)
    g.add_argument("--compile", action="store_true", help="also the rows with the velocity net torch.compile'd")
    g.add_argument("--skip-diffusion", action="store_true", help="leave out LeRobot's diffusion rows")
    g.add_argument("--quick", action="store_true", help="smoke run: few repeats, shrunken default UNet")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", type=Path, default=None, help="write OUT.md and OUT.json")
    g.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    if args.venv is None:
        q = args.quick
        for name, (full, quick) in {"repeats": (60, 3), "diffusion_repeats": (3, 1), "rounds": (6, 1)}.items():
            if getattr(args, name) is None:
                setattr(args, name, quick if q else full)
        args.diffusion_down_dims = latency.QUICK_UNET_DOWN_DIMS + (64,) if q else latency.DEFAULT_UNET_DOWN_DIMS
        if args.horizon % 8:
            p.error(f"--horizon must be a multiple of 8 (LeRobot's 3-level UNet), got {args.horizon}")
        run_generators(args)
        return
    if args.dataset is None:
        p.error("--venv needs --dataset")
    results = {}
    for item in args.venv:
        name, path = item.split("=", 1)
        results[name] = measure(Path(path).resolve(), args.dataset.resolve(), args.steps, args.batch_size,
                                args.log_freq)
        print(f"{name}: {results[name]}", flush=True)
    base = next(iter(results.values()))["step_s"]
    print(f"\n`lerobot-train --policy.type=dmpo`, batch {args.batch_size}, {args.steps} steps, 1 torch thread, "
          f"dataset {args.dataset.name}; medians of LeRobot's per-interval `updt_s` / `data_s`\n")
    print("| stack | lerobot | update s/step | data s/step | total s/step | speed-up vs first row |")
    print("|---|---|---:|---:|---:|---:|")
    for name, r in results.items():
        print(f"| {name} | {r['lerobot']} | {r['updt_s']:.3f} | {r['data_s']:.3f} | {r['step_s']:.3f} | "
              f"{base / r['step_s']:.2f}x |")


if __name__ == "__main__":
    main()
