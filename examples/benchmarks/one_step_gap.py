"""Why one MeanFlow step lags four steps of the same network, measured on a controlled problem.

Data: observation ``x ~ U(-1, 1)^2``; an action chunk of ``horizon = 8`` steps x 2 dims drawn from
one of two strategies (fair coin per sample), like a two-strategy expert:

    a_h = x * (1 - s_h) + m * 0.6 * sin(pi * s_h) * (1, -1) + N(0, 0.02^2),   s_h = (h + 1) / 8, m = +-1

Every variant trains the policy's own ``DMPOModel`` (state encoder + residual-MLP velocity net, the
package defaults unless the variant changes a field) for the same number of Adam steps on the same
seeded batches, then samples 4,000 chunks of held-out observations with 1, 2 and 4 MeanFlow steps
from the same weights. Score per chunk: RMS distance to the nearer of the two true strategy means
(0 = on a mode; the data's own noise is 0.02). Lower is better; "gap" = 1-step error / 4-step error.

    .venv/bin/python examples/benchmarks/one_step_gap.py --out outputs/benchmarks/one_step_gap
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_dmpo.configuration_dmpo import DMPOConfig
from lerobot_dmpo.modeling_dmpo import DMPOModel

HORIZON = 8
LN = {"time_sampler": "logit_normal"}
VARIANTS: dict[str, dict] = {
    "logit_normal (MeanFlow paper)": LN,
    "logit_normal + one_step_fraction 0.1": {**LN, "one_step_fraction": 0.1},
    "logit_normal + one_step_fraction 0.25": {**LN, "one_step_fraction": 0.25},
    "logit_normal + flow_ratio 0.25": {**LN, "flow_ratio": 0.25},
    "logit_normal + adaptive p 0 (MSE)": {**LN, "adaptive_loss_p": 0.0},
    "logit_normal + 50% uniform": {**LN, "uniform_time_fraction": 0.5},
    "uniform": {"time_sampler": "uniform"},
    "uniform + one_step_fraction 0.25": {"time_sampler": "uniform", "one_step_fraction": 0.25},
    "uniform + adaptive p 0": {"time_sampler": "uniform", "adaptive_loss_p": 0.0},
    "uniform_interval": {"time_sampler": "uniform_interval"},
}


def make_data(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(x (n, 2), chunks (n, 8, 2), the two strategy means (n, 2, 8, 2))``."""
    x = torch.rand(n, 2, generator=g) * 2 - 1
    s = (torch.arange(HORIZON) + 1) / HORIZON  # (8,)
    base = x[:, None, :] * (1 - s)[None, :, None]  # (n, 8, 2)
    bump = 0.6 * torch.sin(math.pi * s)[None, :, None] * torch.tensor([1.0, -1.0])  # (1, 8, 2)
    means = torch.stack([base + bump, base - bump], dim=1)  # (n, 2, 8, 2)
    mode = torch.randint(0, 2, (n,), generator=g)
    chunks = means[torch.arange(n), mode] + 0.02 * torch.randn(n, HORIZON, 2, generator=g)
    return x, chunks, means


def mode_error(samples: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
    """RMS distance of each sample ``(n, 8, 2)`` to the nearer strategy mean: ``(n,)``."""
    d = (samples[:, None] - means).pow(2).mean(dim=(2, 3)).sqrt()  # (n, 2)
    return d.min(dim=1).values


def train_and_score(overrides: dict, steps: int, seed: int, batch: int = 256) -> dict:
    cfg = DMPOConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (2,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        horizon=HORIZON, n_action_steps=4, device="cpu", use_ema=False,
        # one observation frame and no uniform admixture unless a variant sets it: the rows of the
        # results file were measured with these (the package defaults before the BC study changed them)
        **{"n_obs_steps": 1, "uniform_time_fraction": 0.0, **overrides},
    )
    torch.manual_seed(seed)
    model = DMPOModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: min(1.0, (i + 1) / 100) * 0.5 * (1 + math.cos(math.pi * i / steps)))
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        x, a, _ = make_data(batch, g)
        loss, _ = model.compute_loss({"observation.state": x[:, None], "action": a})
        opt.zero_grad(set_to_none=True)
        loss.mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()
        sched.step()
    train_s = time.perf_counter() - t0
    model.eval()
    g_eval = torch.Generator().manual_seed(10_000 + seed)  # held-out observations and noise
    x, _, means = make_data(4000, g_eval)
    noise = torch.randn(4000, HORIZON, 2, generator=g_eval)
    out = {"train_s": train_s}
    with torch.no_grad():
        for k in (1, 2, 4):
            samples = model.generate_actions({"observation.state": x[:, None]}, noise=noise, num_steps=k)
            out[f"err_{k}"] = float(mode_error(samples, means).mean())
    out["gap"] = out["err_1"] / out["err_4"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    p.add_argument("--out", default="outputs/benchmarks/one_step_gap")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [n for n in VARIANTS if not args.only or n in args.only.split(",")]
    rows = []
    for name in names:
        runs = [train_and_score(VARIANTS[name], args.steps, seed) for seed in range(args.seeds)]
        row = {"variant": name, **{k: sum(r[k] for r in runs) / len(runs) for k in runs[0]},
               "runs": runs}
        rows.append(row)
        print(f"{name:45s} 1-step {row['err_1']:.4f}  2-step {row['err_2']:.4f}  4-step {row['err_4']:.4f}  "
              f"gap {row['gap']:.2f}x  ({row['train_s']:.0f} s/run)", flush=True)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    lines = [f"# One-step gap on the two-strategy chunk problem ({args.steps} steps x batch 256, "
             f"{args.seeds} seeds, 4,000 held-out chunks)", "",
             "| variant | 1-step err | 2-step err | 4-step err | 1-step / 4-step |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {r['variant']} | {r['err_1']:.4f} | {r['err_2']:.4f} | {r['err_4']:.4f} | {r['gap']:.2f}x |"
              for r in rows]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
