#!/usr/bin/env python
"""What a camera costs DMPO on a CPU, per ViT stem (``--policy.vit_stem``), measured side by side.

For each stem (``conv``, the default; ``strided``; ``patchify``) one ``dmpo`` policy with a square camera
plus ``observation.state`` is built from the same seed, and two things are timed, interleaved over rounds
so that load from other processes hits every stem alike (only the ratios within one run mean something):

- a BC training step at batch 64 (forward + backward + grad clip + AdamW + EMA, what ``lerobot-train``'s
  ``update_policy`` does; random-shift augmentation on, as in training),
- one action chunk at batch 1 (``predict_action_chunk``, one MeanFlow step, ``torch.inference_mode``).

It measures cost only: whether a cheaper stem learns as well is a BC-study question
(``bc_study.py --obs-type pixels_agent_pos`` with ``--policy.vit_stem``).

    .venv/bin/python examples/benchmarks/vit_stem_cost.py --out outputs/benchmarks/vit_stem_cost
    .venv/bin/python examples/benchmarks/vit_stem_cost.py --quick      # smoke run, seconds
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from latency import Method, count_params, fmt_ms, fmt_params, fmt_ratio, rel_command, run_interleaved  # noqa: E402

from lerobot_dmpo import reporting  # noqa: E402
from lerobot_dmpo.nn.encoders import VIT_STEMS  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (lerobot-train runs here use 1)")
    p.add_argument("--image-size", type=int, default=64, help="camera side (PickCube-v1's camera in the BC study: 64)")
    p.add_argument("--state-dim", type=int, default=25, help="observation.state size")
    p.add_argument("--action-dim", type=int, default=4, help="action size (pd_ee_delta_pos: 4)")
    p.add_argument("--batch-size", type=int, default=64, help="training batch")
    p.add_argument("--rounds", type=int, default=4, help="interleaving rounds")
    p.add_argument("--train-repeats", type=int, default=8, help="timed training steps per stem")
    p.add_argument("--chunk-repeats", type=int, default=40, help="timed action chunks per stem")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a smoke run: 32x32 camera, batch 8, few repeats")
    p.add_argument("--out", type=Path, default=None, help="write <out>.md and <out>.json")
    args = p.parse_args(argv)
    if args.quick:
        args.image_size, args.batch_size, args.rounds, args.train_repeats, args.chunk_repeats = 32, 8, 2, 2, 4
    return args


def build(args, stem: str):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    s = args.image_size
    inp = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(args.state_dim,)),
           "observation.images.base_camera": PolicyFeature(type=FeatureType.VISUAL, shape=(3, s, s))}
    out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(args.action_dim,))}
    torch.manual_seed(args.seed)
    return DMPOPolicy(DMPOConfig(input_features=inp, output_features=out, device="cpu", vit_stem=stem))


def methods(args) -> tuple[list[Method], list[Method], dict]:
    g = torch.Generator().manual_seed(args.seed)
    train, chunk, params = [], [], {}
    for stem in VIT_STEMS:
        policy = build(args, stem)
        cfg = policy.config
        batch = {"observation.state": torch.randn(args.batch_size, cfg.n_obs_steps, args.state_dim, generator=g),
                 "observation.images.base_camera": torch.rand(args.batch_size, cfg.n_obs_steps, 3, args.image_size,
                                                              args.image_size, generator=g),
                 "action": torch.rand(args.batch_size, cfg.horizon, args.action_dim, generator=g) * 2 - 1}
        obs = {"observation.state": torch.randn(1, cfg.n_obs_steps, args.state_dim, generator=g),
               "observation.images.base_camera": torch.rand(1, cfg.n_obs_steps, 3, args.image_size, args.image_size,
                                                            generator=g)}
        opt = cfg.get_optimizer_preset().build(policy.get_optim_params())

        def step(policy=policy, opt=opt, batch=batch):
            policy.train()
            loss, _ = policy.forward(batch)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
            opt.step()
            opt.zero_grad()
            policy.update()  # EMA

        def act(policy=policy, obs=obs):
            policy.eval()
            with torch.inference_mode():
                policy.predict_action_chunk(obs)

        vit = policy.model.encoder.image_encoders["observation__images__base_camera"]
        params[stem] = {"policy": count_params(policy.model), "vit": count_params(vit),
                        "stem": count_params(vit.stem)}
        train.append(Method(stem, step, params[stem]["policy"], "-", args.train_repeats, 2))
        chunk.append(Method(stem, act, params[stem]["policy"], 1, args.chunk_repeats, 3))
    return train, chunk, params


def table(train: list[Method], chunk: list[Method], params: dict) -> tuple[str, list[dict]]:
    base_t = train[0].stats()["median_ms"]
    base_c = chunk[0].stats()["median_ms"]
    lines = ["| `vit_stem` | stem params | ViT params | policy params | training step, median ms | speed-up vs `conv` "
             "| action chunk (batch 1), median ms | speed-up vs `conv` |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    rows = []
    for t, c in zip(train, chunk, strict=True):
        ts, cs = t.stats(), c.stats()
        p = params[t.name]
        rows.append({"stem": t.name, "params": p, "train": ts, "chunk": cs,
                     "train_speedup_vs_conv": base_t / ts["median_ms"],
                     "chunk_speedup_vs_conv": base_c / cs["median_ms"]})
        lines.append(f"| `{t.name}` | {fmt_params(p['stem'])} | {fmt_params(p['vit'])} | {fmt_params(p['policy'])} | "
                     f"{fmt_ms(ts['median_ms'])} | {fmt_ratio(base_t / ts['median_ms'])} | "
                     f"{fmt_ms(cs['median_ms'])} | {fmt_ratio(base_c / cs['median_ms'])} |")
    return "\n".join(lines), rows


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    train, chunk, params = methods(args)
    run_interleaved(train, args.rounds, desc="training steps", progress=True)
    run_interleaved(chunk, args.rounds, desc="action chunks", progress=True)
    text, rows = table(train, chunk, params)
    load1 = os.getloadavg()
    lines = [
        "# ViT stem cost: one camera, DMPO defaults otherwise", "",
        f"- command: `{rel_command()}`",
        f"- torch {torch.__version__}, {torch.get_num_threads()} thread(s), CPU: {reporting.cpu_model()}",
        f"- camera {args.image_size}x{args.image_size}, n_obs_steps 2 (both frames encoded), state {args.state_dim}, "
        f"training batch {args.batch_size}; {args.train_repeats} training steps and {args.chunk_repeats} chunks "
        f"per stem, interleaved over {args.rounds} rounds",
        f"- load average {load0[0]:.2f} at start, {load1[0]:.2f} at end (other processes slow every stem alike; "
        "compare ratios, not ms)" + ("; **--quick smoke run, not a benchmark**" if args.quick else ""),
        "", text, "",
        f"wall time {time.perf_counter() - t0:.0f} s",
    ]
    print("\n".join(lines), flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_name(args.out.name + ".md").write_text("\n".join(lines) + "\n")
        args.out.with_name(args.out.name + ".json").write_text(json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "loadavg": [load0, load1], "rows": rows},
            indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(parse_args()))
