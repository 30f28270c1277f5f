#!/usr/bin/env python
"""DMPO latency and training-cost benchmark, measured side by side in one process.

Two tables (markdown on stdout, and with ``--out`` as ``.md`` + ``.json``):

(a) Latency per action chunk at batch 1, state-only observation, CPU:
    DMPO one-step / 2 / 4 steps (``DMPOPolicy.predict_action_chunk``), LeRobot's built-in
    ``diffusion`` policy with DDPM-100, DDIM-10 and DDIM-1, and two physical floors: DMPO's own
    encoder + velocity network called once without the sampler/policy wrapper, and a plain
    ``nn.Sequential`` MLP with the same parameter count.
(b) BC training-step cost (forward + backward + grad clip + AdamW step + EMA update, i.e. what
    ``lerobot-train``'s ``update_policy`` does; batch 64) of MeanFlow-JVP, MeanFlow-finite-difference
    and plain flow matching on the same DMPO network, with the dispersive loss off and on.

All methods run in one process with a pinned torch thread count and are *interleaved*: each round
runs every method (in a rotated order) so load changes from other processes hit all of them
equally. Only ratios within one run are meaningful; report medians.

    .venv/bin/python examples/benchmarks/latency.py --threads 2 --out outputs/benchmarks/latency
    .venv/bin/python examples/benchmarks/latency.py --quick      # smoke run, < 1 min
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_dmpo import reporting

DEFAULT_UNET_DOWN_DIMS = (512, 1024, 2048)  # LeRobot DiffusionConfig default (~253M parameters)
QUICK_UNET_DOWN_DIMS = (16, 32)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):  # no "(default: None)" for the mode-dependent defaults
        return action.help if action.default is None else super()._get_help_string(action)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=_HelpFormatter)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (torch.set_num_threads)")
    p.add_argument("--state-dim", type=int, default=42, help="observation.state size (ManiSkill PickCube: 42)")
    p.add_argument("--action-dim", type=int, default=4, help="action size (pd_ee_delta_pos: 4)")
    p.add_argument("--horizon", type=int, default=16, help="action-chunk length, same for every policy")
    p.add_argument("--n-obs-steps", type=int, default=2, help="observation history, same for every policy")
    p.add_argument("--n-action-steps", type=int, default=8, help="executed actions per chunk (no effect on cost)")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls per fast method (DMPO, floors) [default 300; --quick 10]")
    p.add_argument("--ddim-repeats", type=int, default=None, help="timed calls of DDIM-10 and DDIM-1 [default 10; --quick 1]")
    p.add_argument("--ddpm-repeats", type=int, default=None, help="timed calls of DDPM-100 (~10 s each) [default 3; --quick 1]")
    p.add_argument("--rounds", type=int, default=None, help="interleaving rounds [default 10; --quick 1]")
    p.add_argument("--warmup", type=int, default=None, help="untimed warm-up calls per fast method [default 20; --quick 3]")
    p.add_argument("--train-repeats", type=int, default=None, help="timed training steps per variant [default 100; --quick 4]")
    p.add_argument("--train-batch-size", type=int, default=64)
    p.add_argument("--diffusion-down-dims", type=int, nargs="+", default=None,
                   help=f"UNet down_dims of the diffusion baseline [default {' '.join(map(str, DEFAULT_UNET_DOWN_DIMS))} "
                        f"(LeRobot's); --quick {' '.join(map(str, QUICK_UNET_DOWN_DIMS))}]")
    p.add_argument("--skip-diffusion", action="store_true", help="leave out the LeRobot diffusion rows")
    p.add_argument("--skip-train", action="store_true", help="leave out table (b)")
    p.add_argument("--quick", action="store_true", help="smoke run: few repeats, shrunken diffusion UNet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write OUT.md and OUT.json (a .md/.json suffix is dropped)")
    p.add_argument("--no-progress", action="store_true", help="disable the tqdm progress bars")
    args = p.parse_args(argv)
    q = args.quick
    defaults = {"repeats": (300, 10), "ddim_repeats": (10, 1), "ddpm_repeats": (3, 1), "rounds": (10, 1),
                "warmup": (20, 3), "train_repeats": (100, 4),
                "diffusion_down_dims": (DEFAULT_UNET_DOWN_DIMS, QUICK_UNET_DOWN_DIMS)}
    for name, (full, quick) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if q else full)
    args.diffusion_down_dims = tuple(args.diffusion_down_dims)
    for name in ("threads", "state_dim", "action_dim", "horizon", "n_obs_steps", "n_action_steps", "repeats",
                 "ddim_repeats", "ddpm_repeats", "rounds", "train_repeats", "train_batch_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        p.error("--warmup must be >= 0")
    if args.n_action_steps > args.horizon - args.n_obs_steps + 1:
        p.error(f"--n-action-steps must be <= horizon - n_obs_steps + 1 = {args.horizon - args.n_obs_steps + 1}")
    factor = 2 ** len(args.diffusion_down_dims)
    if not args.skip_diffusion and args.horizon % factor:
        p.error(f"LeRobot's diffusion UNet needs --horizon to be a multiple of 2**len(down_dims) = {factor}; "
                f"got --horizon {args.horizon} (change --horizon or --diffusion-down-dims, or --skip-diffusion)")
    return args


# -- helpers -------------------------------------------------------------------------------------


def count_params(*modules: nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


def fmt_params(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}k"


def fmt_ms(x: float) -> str:
    return f"{x:.1f}" if x >= 100 else f"{x:.2f}" if x >= 1 else f"{x:.3f}"


def fmt_ratio(x: float) -> str:
    return f"{x:.0f}x" if x >= 100 else f"{x:.1f}x" if x >= 10 else f"{x:.2f}x"


def spread(total: int, rounds: int, j: int) -> int:
    """Calls of a method in round ``j`` so that ``total`` calls spread evenly over ``rounds``."""
    return (j + 1) * total // rounds - j * total // rounds


def rel_command() -> str:
    exe = sys.executable
    try:
        rel = os.path.relpath(exe)
        exe = rel if not rel.startswith("..") else exe
    except ValueError:
        pass
    return shlex.join([exe, *sys.argv])


@dataclass
class Method:
    name: str
    fn: Callable[[], object]
    params: int
    nfe: int | str
    repeats: int
    warmup: int
    note: str = ""
    times_ms: list[float] = field(default_factory=list)

    def stats(self) -> dict:
        t = np.asarray(self.times_ms)
        return {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)), "n": int(t.size)}


def run_interleaved(methods: list[Method], rounds: int, *, desc: str, progress: bool) -> None:
    """Warm up every method, then time ``repeats`` calls of each, interleaved over ``rounds``.

    Each round runs every method (its share of calls, back to back), starting at a different
    method each round, so slow drifts in machine load are shared by all methods.
    """
    for m in methods:
        for _ in range(m.warmup):
            m.fn()
    total = sum(m.repeats for m in methods)
    bar = tqdm(total=total, desc=desc, disable=not progress, file=sys.stderr, mininterval=1.0, dynamic_ncols=True)
    for j in range(rounds):
        order = methods[j % len(methods):] + methods[: j % len(methods)]
        for m in order:
            n = spread(m.repeats, rounds, j)
            if n:
                bar.set_postfix_str(m.name[:40], refresh=False)
            for _ in range(n):
                t0 = time.perf_counter()
                m.fn()
                m.times_ms.append((time.perf_counter() - t0) * 1e3)
                bar.update(1)
    bar.close()


# -- builders ------------------------------------------------------------------------------------


def features(args, *, env_state: bool):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inp = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(args.state_dim,))}
    if env_state:
        inp["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(args.state_dim,))
    out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(args.action_dim,))}
    return inp, out


def build_dmpo(args, **overrides):
    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    inp, out = features(args, env_state=False)
    torch.manual_seed(args.seed)
    cfg = DMPOConfig(input_features=inp, output_features=out, horizon=args.horizon, n_obs_steps=args.n_obs_steps,
                     n_action_steps=args.n_action_steps, device="cpu", **overrides)
    return DMPOPolicy(cfg)


def build_diffusion(args, scheduler: str, steps: int, unet: nn.Module | None = None):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    # LeRobot's diffusion policy needs `observation.state` plus an image or an environment state: the
    # same state vector goes in both (its global conditioning is then 2 * state_dim per obs step).
    inp, out = features(args, env_state=True)
    torch.manual_seed(args.seed)
    # With a UNet to share, build a cheap one-level throw-away UNet instead of a second full one.
    kw = {"down_dims": args.diffusion_down_dims if unet is None else QUICK_UNET_DOWN_DIMS[:1]}
    cfg = DiffusionConfig(input_features=inp, output_features=out, horizon=args.horizon, n_obs_steps=args.n_obs_steps,
                          n_action_steps=args.n_action_steps, noise_scheduler_type=scheduler,
                          num_inference_steps=steps, device="cpu", **kw)
    policy = DiffusionPolicy(cfg)
    if unet is not None:
        # One UNet shared by the DDPM and DDIM variants: identical weights and memory layout.
        policy.diffusion.unet = unet
        policy.config.down_dims = args.diffusion_down_dims
    return policy.eval()


def matched_mlp(in_dim: int, out_dim: int, target_params: int, n_hidden: int = 6) -> nn.Sequential:
    """``Linear(in, H) + n_hidden x Linear(H, H) + Linear(H, out)`` with Mish, H chosen so the
    parameter count is as close as possible to ``target_params``."""
    def n_params(h: int) -> int:
        return (in_dim + 1) * h + n_hidden * (h + 1) * h + (h + 1) * out_dim
    h = min(range(8, 4097), key=lambda h: abs(n_params(h) - target_params))
    layers: list[nn.Module] = [nn.Linear(in_dim, h), nn.Mish()]
    for _ in range(n_hidden):
        layers += [nn.Linear(h, h), nn.Mish()]
    layers.append(nn.Linear(h, out_dim))
    return nn.Sequential(*layers)


# -- (a) latency ---------------------------------------------------------------------------------


def latency_methods(args) -> tuple[list[Method], dict]:
    info: dict = {}
    obs_state = torch.randn(1, args.n_obs_steps, args.state_dim)
    dmpo_batch = {"observation.state": obs_state}
    methods: list[Method] = []

    dmpo = {k: build_dmpo(args, num_inference_steps=k).eval() for k in (1, 2, 4)}
    net = dmpo[1].inference_model
    net_params = count_params(net.encoder, net.velocity)
    info["dmpo_network_params"] = net_params
    info["dmpo_policy_params_total"] = count_params(dmpo[1])
    for k, pol in dmpo.items():
        methods.append(Method(
            f"DMPO {k}-step (predict_action_chunk)" if k > 1 else "DMPO one-step (predict_action_chunk)",
            lambda pol=pol: pol.predict_action_chunk(dmpo_batch), net_params, k, args.repeats, args.warmup))

    # Floor 1: DMPO's own network, one evaluation, no policy wrapper / sampler / noise draw / clamp.
    obs = {"observation.state": obs_state}
    noise = torch.randn(1, args.horizon, args.action_dim)
    one, zero = torch.ones(1), torch.zeros(1)
    methods.append(Method(
        "floor: DMPO encoder + velocity net, 1 call", lambda: net.velocity(noise, one, zero, net.encoder(obs)),
        net_params, 1, args.repeats, args.warmup))

    # Floor 2: a plain MLP of the same parameter count (obs history + noisy chunk in, chunk out).
    in_dim = args.n_obs_steps * args.state_dim + args.horizon * args.action_dim
    torch.manual_seed(args.seed)
    mlp = matched_mlp(in_dim, args.horizon * args.action_dim, net_params).eval()
    x = torch.randn(1, in_dim)
    width = mlp[0].out_features
    info["mlp_floor"] = {"in_dim": in_dim, "width": width, "linear_layers": sum(isinstance(m, nn.Linear) for m in mlp)}
    methods.append(Method(
        f"floor: nn.Sequential MLP ({info['mlp_floor']['linear_layers']} Linear, width {width}), 1 call",
        lambda: mlp(x), count_params(mlp), 1, args.repeats, args.warmup))

    if not args.skip_diffusion:
        ddpm = build_diffusion(args, "DDPM", 100)
        unet = ddpm.diffusion.unet
        ddim10 = build_diffusion(args, "DDIM", 10, unet=unet)
        ddim1 = build_diffusion(args, "DDIM", 1, unet=unet)
        d_params = count_params(ddpm)
        info["diffusion_params"] = d_params
        info["diffusion_down_dims"] = list(args.diffusion_down_dims)
        tag = "" if args.diffusion_down_dims == DEFAULT_UNET_DOWN_DIMS else \
            f" [SHRUNK UNet {','.join(map(str, args.diffusion_down_dims))}]"
        dbatch = {"observation.state": obs_state, "observation.environment_state": obs_state}
        for pol in (ddpm, ddim10, ddim1):
            pol.reset()
        # DDPM-100 is not warmed up separately: it runs the same (shared) UNet the DDIM rows warm up.
        methods += [
            Method(f"LeRobot diffusion DDPM-100{tag}", lambda: ddpm.predict_action_chunk(dbatch), d_params, 100,
                   args.ddpm_repeats, 0),
            Method(f"LeRobot diffusion DDIM-10{tag}", lambda: ddim10.predict_action_chunk(dbatch), d_params, 10,
                   args.ddim_repeats, 1),
            Method(f"LeRobot diffusion DDIM-1{tag}", lambda: ddim1.predict_action_chunk(dbatch), d_params, 1,
                   args.ddim_repeats, 1),
        ]
    return methods, info


def latency_table(methods: list[Method]) -> tuple[str, list[dict]]:
    base = next(m for m in methods if m.name.startswith("DMPO one-step")).stats()["median_ms"]
    floor = next(m for m in methods if m.name.startswith("floor: DMPO")).stats()["median_ms"]
    rows = []
    lines = ["| method | params | NFE | n | median ms | p90 ms | time / DMPO one-step | time / net floor |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in methods:
        s = m.stats()
        r = {"method": m.name, "params": m.params, "nfe": m.nfe, **s, "ratio_vs_dmpo1": s["median_ms"] / base,
             "ratio_vs_floor": s["median_ms"] / floor, "times_ms": m.times_ms}
        rows.append(r)
        lines.append(f"| {m.name} | {fmt_params(m.params)} | {m.nfe} | {s['n']} | {fmt_ms(s['median_ms'])} | "
                     f"{fmt_ms(s['p90_ms'])} | {fmt_ratio(r['ratio_vs_dmpo1'])} | {fmt_ratio(r['ratio_vs_floor'])} |")
    return "\n".join(lines), rows


# -- (b) training step ---------------------------------------------------------------------------


def train_step(policy: nn.Module) -> Callable[[dict[str, Tensor]], None]:
    """``step(batch)``: one BC step as lerobot-train's ``update_policy`` takes it (minus logging /
    accelerator / lr schedule): forward, backward, grad-norm clip and step of the policy's optimiser
    preset, then ``policy.update()`` where the policy has one (DMPO's EMA)."""
    preset = policy.config.get_optimizer_preset()
    opt = preset.build(policy.get_optim_params())
    update = getattr(policy, "update", None)

    def step(batch: dict[str, Tensor]) -> None:
        loss, _ = policy.forward(batch)
        loss.backward()
        if preset.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        opt.step()
        opt.zero_grad()
        if update is not None:
            update()
    return step


def train_methods(args) -> list[Method]:
    b = args.train_batch_size
    gen = torch.Generator().manual_seed(args.seed)
    batch = {
        "observation.state": torch.randn(b, args.n_obs_steps, args.state_dim, generator=gen),
        "action": torch.rand(b, args.horizon, args.action_dim, generator=gen) * 2 - 1,
    }
    variants = [("MeanFlow, JVP target", {"target_method": "jvp"}),
                ("MeanFlow, finite-difference target", {"target_method": "finite_difference"}),
                ("plain flow matching", {"generator": "flow_matching"})]
    methods = []
    for disp in ("none", "infonce_l2"):
        for name, kw in variants:
            policy = build_dmpo(args, dispersive_variant=disp, **kw).train()
            label = f"{name} (dispersive {'off' if disp == 'none' else disp})"
            step = train_step(policy)
            methods.append(Method(label, lambda step=step: step(batch), count_params(policy.model), "-",
                                  args.train_repeats, max(2, args.warmup // 4), note=disp))
    return methods


def train_table(methods: list[Method]) -> tuple[str, list[dict]]:
    lines = ["| method | dispersive | trained params | n | median ms/step | p90 ms/step | ratio vs flow matching |",
             "|---|---|---:|---:|---:|---:|---:|"]
    rows = []
    for m in methods:
        fm = next(x for x in methods if x.note == m.note and x.name.startswith("plain flow matching"))
        s = m.stats()
        ratio = s["median_ms"] / fm.stats()["median_ms"]
        name = m.name.rsplit(" (dispersive", 1)[0]
        rows.append({"method": name, "dispersive": m.note, "params": m.params, **s, "ratio_vs_flow_matching": ratio,
                     "times_ms": m.times_ms})
        lines.append(f"| {name} | {'off' if m.note == 'none' else m.note} | {fmt_params(m.params)} | {s['n']} | "
                     f"{fmt_ms(s['median_ms'])} | {fmt_ms(s['p90_ms'])} | {fmt_ratio(ratio)} |")
    return "\n".join(lines), rows


# -- main ----------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(args.seed)
    progress = not args.no_progress
    meta = {
        "command": rel_command(),
        "torch": torch.__version__,
        "lerobot": __import__("lerobot").__version__,
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "cpu": reporting.cpu_model(),
        "logical_cpus": os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "quick": args.quick,
        "shapes": {"state_dim": args.state_dim, "action_dim": args.action_dim, "horizon": args.horizon,
                   "n_obs_steps": args.n_obs_steps, "batch_latency": 1, "batch_train": args.train_batch_size},
    }
    header = [
        "# DMPO benchmark",
        "",
        f"- command: `{meta['command']}`",
        f"- torch {meta['torch']}, lerobot {meta['lerobot']}, torch threads {meta['threads']} "
        f"(interop {meta['interop_threads']}), CPU: {meta['cpu']} ({meta['logical_cpus']} logical CPUs)",
        f"- load average at start: {' / '.join(f'{x:.2f}' for x in meta['loadavg_start'])} (1 / 5 / 15 min)",
        f"- shapes: observation.state {args.state_dim} x n_obs_steps {args.n_obs_steps}, action {args.action_dim} "
        f"x horizon {args.horizon}; latency batch 1, training batch {args.train_batch_size}; CPU, float32",
    ]
    if args.quick:
        header.append("- **--quick smoke run**: few repeats" + (
            f", diffusion UNet shrunk to down_dims={list(args.diffusion_down_dims)}" if not args.skip_diffusion else "")
            + "; the numbers are not a benchmark.")
    print("\n".join(header), flush=True)

    sections = header[:]
    result: dict = {"meta": meta}
    t_start = time.perf_counter()

    with torch.inference_mode():
        methods, info = latency_methods(args)
        run_interleaved(methods, args.rounds, desc="latency", progress=progress)
    table_a, rows_a = latency_table(methods)
    d_note = "" if args.skip_diffusion else (
        f" LeRobot `diffusion`: default config except horizon / n_obs_steps / n_action_steps and the scheduler"
        f" (down_dims={list(args.diffusion_down_dims)}), state given as `observation.state` and as"
        f" `observation.environment_state`; DDPM-100 timed {args.ddpm_repeats}x and DDIM {args.ddim_repeats}x only"
        " (column n) because one DDPM chunk takes seconds.")
    text_a = "\n".join([
        "", f"## (a) Latency per action chunk (batch 1, {args.threads} threads, torch.inference_mode)", "",
        table_a, "",
        f"DMPO: `DMPOPolicy.predict_action_chunk`, default config except horizon={args.horizon}, "
        f"n_obs_steps={args.n_obs_steps} and num_inference_steps (EMA weights, normalised tensors, no processors). "
        f"'time / DMPO one-step' = the speed-up of DMPO one-step over that row. Floors: DMPO's encoder + velocity "
        f"network called once directly, and an MLP with the same parameter count.{d_note} Methods are interleaved "
        f"over {args.rounds} rounds after warm-up.",
    ])
    print(text_a, flush=True)
    sections.append(text_a)
    result["latency"] = {"rows": rows_a, **info}

    if not args.skip_train:
        tmethods = train_methods(args)
        run_interleaved(tmethods, args.rounds, desc="train", progress=progress)
        table_b, rows_b = train_table(tmethods)
        text_b = "\n".join([
            "", f"## (b) BC training step (batch {args.train_batch_size}, {args.threads} threads)", "",
            table_b, "",
            "One step = `DMPOPolicy.forward` + backward + grad-norm clip + AdamW step + EMA update (as in "
            "lerobot-train). Same DMPO network and config for all rows; ratios are against plain flow matching "
            "with the same dispersive setting (infonce_l2 = the DMPO default, on the observation embedding).",
        ])
        print(text_b, flush=True)
        sections.append(text_b)
        result["train"] = {"rows": rows_b}

    meta["loadavg_end"] = list(os.getloadavg())
    meta["wall_s"] = time.perf_counter() - t_start
    footer = (f"\nload average at end: {' / '.join(f'{x:.2f}' for x in meta['loadavg_end'])}; "
              f"benchmark wall time {meta['wall_s']:.0f} s")
    print(footer, flush=True)
    sections.append(footer)

    if args.out is not None:
        stem = args.out.with_suffix("") if args.out.suffix in (".md", ".json") else args.out
        stem.parent.mkdir(parents=True, exist_ok=True)
        stem.with_name(stem.name + ".md").write_text("\n".join(sections) + "\n")
        stem.with_name(stem.name + ".json").write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
        print(f"wrote {stem}.md and {stem}.json", flush=True)
    return 0


def _json_default(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Tensor):
        return x.tolist()
    raise TypeError(type(x))


if __name__ == "__main__":
    sys.exit(main(parse_args()))
