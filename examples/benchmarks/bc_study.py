"""BC study on a real task: one step vs four steps of the same checkpoint, per training variant.

For every variant (a set of ``--policy.*`` overrides of the ``dmpo`` defaults): ``lerobot-train`` on
the same recorded demonstrations and budget, then ``lerobot-eval`` of the *same* checkpoint with
``--policy.num_inference_steps=1`` and ``=4`` on held-out env seeds (``seed + 1,000,000 + i``; the
demonstrations use ``seed + i``, checked from both output files). Writes ``results.json``,
``results.md`` and ``one_vs_four_<task>.png`` under ``--out`` and prints the table.

    .venv/bin/python examples/benchmarks/bc_study.py --task PickCube-v1 --variants default,uniform
    .venv/bin/python examples/benchmarks/bc_study.py --list

Two trainings run at a time (``--parallel``), one torch thread each. Finished trainings and
evaluations in ``--out`` are reused, so an interrupted study resumes.
"""

from __future__ import annotations

import argparse
import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lerobot_dmpo import reporting

# name -> lerobot-train --policy.* overrides. Every variant spells out the fields the package defaults
# changed after this study (n_obs_steps / horizon / uniform_time_fraction, and the dispersive term, on
# until the study measured it), so a name means the same training whatever the defaults are; "default"
# alone follows them.
_DISPERSIVE_ON = ["--policy.dispersive_variant=infonce_l2"]
_ONE_FRAME_SHAPE = [*_DISPERSIVE_ON, "--policy.n_obs_steps=1", "--policy.horizon=8"]
_ONE_FRAME = [*_ONE_FRAME_SHAPE, "--policy.uniform_time_fraction=0"]  # the defaults before the study
_TWO_FRAMES = [*_DISPERSIVE_ON, "--policy.n_obs_steps=2", "--policy.horizon=9"]


def _set(base: list[str], *flags: str) -> list[str]:
    """``base`` with each of ``flags`` replacing the flag of the same name (appended when absent)."""
    names = {f.split("=", 1)[0] for f in flags}
    return [f for f in base if f.split("=", 1)[0] not in names] + list(flags)


VARIANTS: dict[str, list[str]] = {
    "default": [],
    "logit_normal": [*_ONE_FRAME, "--policy.time_sampler=logit_normal"],
    "uniform": [*_ONE_FRAME, "--policy.time_sampler=uniform"],
    "uniform_interval": [*_ONE_FRAME, "--policy.time_sampler=uniform_interval"],
    "mix_0.5": [*_ONE_FRAME_SHAPE, "--policy.time_sampler=logit_normal", "--policy.uniform_time_fraction=0.5"],
    "mix_0.25": [*_ONE_FRAME_SHAPE, "--policy.time_sampler=logit_normal", "--policy.uniform_time_fraction=0.25"],
    "logit_normal_one_step_0.25": [*_ONE_FRAME, "--policy.time_sampler=logit_normal",
                                   "--policy.one_step_fraction=0.25"],
    "flow_ratio_0.25": [*_ONE_FRAME, "--policy.flow_ratio=0.25"],
    "adaptive_p_0": [*_ONE_FRAME, "--policy.adaptive_loss_p=0.0"],
    "no_dispersive": _set(_ONE_FRAME, "--policy.dispersive_variant=none"),
    "no_ema": [*_ONE_FRAME, "--policy.use_ema=false"],
    "horizon_16": [*_ONE_FRAME, "--policy.horizon=16", "--policy.n_action_steps=8"],
    "n_action_steps_2": [*_ONE_FRAME, "--policy.n_action_steps=2"],
    "n_action_steps_8": [*_ONE_FRAME, "--policy.n_action_steps=8"],
    "n_obs_steps_2": [*_TWO_FRAMES, "--policy.uniform_time_fraction=0"],
    "obs2_mix_0.25": [*_TWO_FRAMES, "--policy.uniform_time_fraction=0.25"],
    "obs2_mix_0.5": [*_TWO_FRAMES, "--policy.uniform_time_fraction=0.5"],
    "obs2_act8": [*_TWO_FRAMES, "--policy.uniform_time_fraction=0", "--policy.n_action_steps=8"],
    "obs3": [*_DISPERSIVE_ON, "--policy.n_obs_steps=3", "--policy.horizon=10", "--policy.uniform_time_fraction=0"],
    "lr_1e-3": [*_ONE_FRAME, "--policy.optimizer_lr=1e-3"],
    "wide_512x4": [*_ONE_FRAME, "--policy.hidden_dim=512", "--policy.num_blocks=4"],
    "finite_difference": [*_ONE_FRAME, "--policy.target_method=finite_difference"],
}
# Ablations around the two-frame recipe (obs2_mix_0.25: the package default but for the dispersive term, on
# here): one field changed each.
# ``--batch_size`` after the study's own ``--batch-size`` overrides it (the last value lerobot-train gets wins).
_RECIPE = VARIANTS["obs2_mix_0.25"]
VARIANTS.update({
    "rec_no_ema": [*_RECIPE, "--policy.use_ema=false"],
    "rec_ema_0.999": [*_RECIPE, "--policy.ema_decay=0.999"],
    "rec_flow_ratio_0.25": [*_RECIPE, "--policy.flow_ratio=0.25"],
    "rec_adaptive_p_0": [*_RECIPE, "--policy.adaptive_loss_p=0.0"],
    "rec_finite_difference": [*_RECIPE, "--policy.target_method=finite_difference"],
    "rec_batch_256": [*_RECIPE, "--batch_size=256"],
    "rec_dropout_0.1": [*_RECIPE, "--policy.dropout=0.1"],
    "rec_state_noise_0.05": [*_RECIPE, "--policy.state_noise_std=0.05"],
    "rec_state_noise_0.1": [*_RECIPE, "--policy.state_noise_std=0.1"],
    "rec_no_dispersive": _set(_RECIPE, "--policy.dispersive_variant=none"),  # the package defaults
    # the dispersive study: where the features are taken (the recipe: the observation embedding) and the loss
    "rec_disp_early": [*_RECIPE, "--policy.dispersive_layer=early"],
    "rec_disp_mid": [*_RECIPE, "--policy.dispersive_layer=mid"],
    "rec_disp_late": [*_RECIPE, "--policy.dispersive_layer=late"],
    "rec_disp_cosine": _set(_RECIPE, "--policy.dispersive_variant=infonce_cosine"),
    "rec_disp_hinge": _set(_RECIPE, "--policy.dispersive_variant=hinge"),
    "rec_disp_covariance": _set(_RECIPE, "--policy.dispersive_variant=covariance"),
})
# Around the package defaults (rec_no_dispersive): half the batch on uniform times instead of a quarter, the
# admixture that halved the one-step error of the controlled problem, against PickCube's last 3-4 points.
VARIANTS["defaults_mix_0.5"] = _set(VARIANTS["rec_no_dispersive"], "--policy.uniform_time_fraction=0.5")
# The pixel dispersive study (--obs-type pixels_agent_pos, `make bench-dispersive`) with the ViT's strided stem,
# whose training step is ~7x cheaper on this CPU than the default convolution stem's: the defaults
# (strided_no_dispersive), the recipe's term on the observation embedding (strided_dispersive), and every other
# layer / loss of the state study's dispersive rows, each with the strided stem.
_STRIDED = "--policy.vit_stem=strided"
VARIANTS["strided_no_dispersive"] = [*VARIANTS["rec_no_dispersive"], _STRIDED]
VARIANTS["strided_dispersive"] = [*_RECIPE, _STRIDED]
for _name in ("early", "mid", "late", "cosine", "hinge", "covariance"):
    VARIANTS[f"strided_disp_{_name}"] = [*VARIANTS[f"rec_disp_{_name}"], _STRIDED]


# name -> lerobot-eval overrides of a trained checkpoint (one MeanFlow step), for inference-time settings that
# need no retraining: how many actions of each chunk run before the policy re-plans, and whether each
# re-plan draws a fresh initial noise or reuses the episode's (``hold_noise``), or re-planning at every step
# and executing ACT's temporal ensemble of the overlapping chunks (``temporal_ensemble_coeff``).
_HOLD = ["--policy.hold_noise=true"]
EVAL_VARIANTS: dict[str, list[str]] = {
    "act1": ["--policy.n_action_steps=1"],
    "act2": ["--policy.n_action_steps=2"],
    "act6": ["--policy.n_action_steps=6"],
    "act8": ["--policy.n_action_steps=8"],
    "hold": _HOLD,
    "act1_hold": ["--policy.n_action_steps=1", *_HOLD],
    "act2_hold": ["--policy.n_action_steps=2", *_HOLD],
    "act8_hold": ["--policy.n_action_steps=8", *_HOLD],
    "ensemble_0.01": ["--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01"],
    "ensemble_0.1": ["--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.1"],
    "ensemble_0.01_4steps": ["--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01",
                             "--policy.num_inference_steps=4"],
}


def _tag(name: str, steps: int, train_seed: int) -> str:
    return f"{name}_{steps}" + (f"_s{train_seed}" if train_seed else "")


def train(args, name: str, data: Path, out: Path, steps: int, train_seed: int) -> dict:
    run_dir = out / _tag(name, steps, train_seed)
    ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"
    log = out / "logs" / f"train_{_tag(name, steps, train_seed)}.log"
    if not ckpt.exists():
        if run_dir.exists():
            shutil.rmtree(run_dir)
        reporting.lerobot_train(data, run_dir, steps=steps, batch_size=args.batch_size, seed=train_seed, log=log,
                                threads=1, extra_args=VARIANTS[name])
    text = log.read_text(errors="replace")
    rows = reporting.parse_train_log(text)
    return {"checkpoint": str(ckpt), "train_rows": rows, "train_wall_s": _train_seconds(text),
            "train_cpu_s": reporting.cpu_seconds(text)}


def _train_seconds(text: str) -> float | None:
    """Wall time of a finished ``lerobot-train`` run from its progress bar (``[mm:ss<``)."""
    import re

    stamps = re.findall(r"\[(?:(\d+):)?(\d+):(\d+)<", text)
    if not stamps:
        return None
    h, m, s = stamps[-1]
    return int(h or 0) * 3600 + int(m) * 60 + int(s)


def _env_args(args) -> list[str]:
    """``lerobot-eval`` env options that build the env like the data was recorded (pixel studies; the
    arguments of ``diffusion_baseline.py``, which evaluates through :func:`evaluate`, have no ``obs_type``)."""
    if getattr(args, "obs_type", "state") == "state":
        return []
    return [f"--env.obs_type={args.obs_type}", f"--env.image_size={args.image_size}"]


def _obs_label(args) -> str:
    return "" if args.obs_type == "state" else f" ({args.obs_type}, {args.image_size}x{args.image_size} camera)"


def study_dir(args) -> Path:
    """``--out/<task>`` for state observations, ``--out/<task>_pixels<size>_<demos>demos`` for pixels (the
    dispersive study records several demonstration counts of one task)."""
    name = args.task
    if args.obs_type != "state":
        name += f"_pixels{args.image_size}_{args.demos}demos"
    return Path(args.out).resolve() / name


def evaluate(args, data: Path, ckpt: str, out_dir: Path, extra_args: list[str]) -> dict:
    """``lerobot-eval`` of ``ckpt`` on the held-out seeds (reused when ``out_dir`` has its result), with the
    recording/evaluation seed disjointness checked from both files."""
    from lerobot_dmpo.envs import get_task

    if (out_dir / "eval_info.json").exists():
        info = reporting.read_eval_info(out_dir)
    else:
        info = reporting.lerobot_eval(ckpt, suite=get_task(args.task).suite, task=args.task,
                                      n_episodes=args.eval_episodes, seed=_eval_seed(args),
                                      out=out_dir, log=out_dir.parent / "logs" / f"eval_{out_dir.name}.log",
                                      threads=1, extra_args=[*_env_args(args), *extra_args])
    info["seeds"] = reporting.check_held_out(data, out_dir)
    return info


def run_variant(args, name: str, data: Path, out: Path, steps: int, train_seed: int) -> dict:
    tr = train(args, name, data, out, steps, train_seed)
    res = {"variant": name, "train_steps": steps, "train_seed": train_seed, "overrides": VARIANTS[name],
           "train_wall_s": tr["train_wall_s"], "train_cpu_s": tr["train_cpu_s"]}
    tag, suffix = _tag(name, steps, train_seed), _seed_suffix(args)
    for k in (1, 4):
        res[f"{k}-step"] = evaluate(args, data, tr["checkpoint"], out / f"eval_{tag}_k{k}{suffix}",
                                    [f"--policy.num_inference_steps={k}"])
    for ev in args.eval_variants:
        res.setdefault("eval_variants", {})[ev] = evaluate(
            args, data, tr["checkpoint"], out / f"eval_{tag}_k1_{ev}{suffix}",
            ["--policy.num_inference_steps=1", *EVAL_VARIANTS[ev]])
    last = tr["train_rows"][-1] if tr["train_rows"] else {}
    res["final_meanflow_loss"] = last.get("meanflow_loss")
    print(f"{name:28s} steps {steps:5d} seed {train_seed}  1-step {res['1-step']['success_rate']:.0%}  "
          f"4-step {res['4-step']['success_rate']:.0%}"
          + "".join(f"  {ev} {e['success_rate']:.0%}" for ev, e in res.get("eval_variants", {}).items()), flush=True)
    return res


def _eval_seed(args) -> int:
    """First env seed of the evaluations (``diffusion_baseline.py``'s arguments have no ``eval_seed``)."""
    seed = getattr(args, "eval_seed", None)
    return reporting.held_out_seed(args.seed) if seed is None else seed


def _seed_suffix(args) -> str:
    """File-name suffix of an evaluation on other held-out seeds than the default ``seed + 1,000,000``
    (a confirmation run), so its evaluations and tables sit beside the default ones."""
    return "" if _eval_seed(args) == reporting.held_out_seed(args.seed) else f"_evalseed{_eval_seed(args)}"


def _backfill_episodes(out: Path, suffix: str, results: list[dict]) -> None:
    """Give rows written before evaluations kept their per-episode successes those successes, from the
    evaluation folders where they are still on disk (rows without them show '-' in the paired column)."""
    for r in results:
        for k in (1, 4):
            ev = r[f"{k}-step"]
            folder = out / f"eval_{_tag(r['variant'], r['train_steps'], r.get('train_seed', 0))}_k{k}{suffix}"
            if "episode_successes" not in ev and (folder / "eval_info.json").exists():
                fresh = reporting.read_eval_info(folder)
                if fresh["env_seeds"] == ev["env_seeds"]:
                    ev["episode_successes"] = fresh["episode_successes"]


def _discordant(pairs: list[tuple[dict, dict, str]]) -> tuple[int, int, float] | None:
    """Episodes only the second evaluation of each pair solved, only the first solved, and the exact McNemar
    p of the difference, pooled over ``pairs`` of evaluations on the same env seeds (the third item names the
    pair in an error); None when an evaluation lacks its per-episode successes."""
    only_b = only_a = 0
    for a_eval, b_eval, what in pairs:
        if "episode_successes" not in a_eval or "episode_successes" not in b_eval:
            return None
        if a_eval["env_seeds"] != b_eval["env_seeds"]:
            raise ValueError(f"{what}: the two evaluations ran on different env seeds, so they cannot be paired")
        for a, b in zip(a_eval["episode_successes"], b_eval["episode_successes"], strict=True):
            only_b += b and not a
            only_a += a and not b
    return only_b, only_a, reporting.mcnemar_exact(only_b, only_a)


def paired(rows: list[dict]) -> tuple[int, int, float] | None:
    """Episodes only 4 steps solved, only 1 step solved, and the exact McNemar p of the difference, pooled
    over ``rows`` (the same checkpoint sampled both ways on the same env seeds); None when a row lacks its
    per-episode successes."""
    return _discordant([(r["1-step"], r["4-step"], f"{r['variant']} seed {r.get('train_seed', 0)}, 1 vs 4 steps")
                        for r in rows])


def against_reference(rows: list[dict], reference: list[dict], k: int) -> dict | None:
    """``k``-step success of ``rows`` against the ``reference`` variant's runs of the same training seeds,
    episode by episode on the same env seeds: the seeds paired, both pooled rates, the per-seed differences
    (points), and the discordant episodes (only the variant / only the reference solved) with their exact
    McNemar p (None: no common training seed)."""
    ref = {r.get("train_seed", 0): r for r in reference}
    twin = [(r, ref[r.get("train_seed", 0)]) for r in rows if r.get("train_seed", 0) in ref]
    if not twin:
        return None
    key = f"{k}-step"
    per_seed = [100 * (r[key]["success_rate"] - t[key]["success_rate"]) for r, t in twin]
    pair = _discordant([(t[key], r[key], f"{r['variant']} vs {t['variant']} seed {r.get('train_seed', 0)}, {k} "
                         "step(s)") for r, t in twin])
    return {"seeds": [r.get("train_seed", 0) for r, _ in twin], "rate": pooled([r for r, _ in twin], k)[0],
            "ref_rate": pooled([t for _, t in twin], k)[0], "per_seed": per_seed, "paired": pair}


def _reference_table(groups: dict[tuple[str, int], list[dict]], reference: str) -> list[str]:
    """Markdown lines: every other variant's one- and four-step success against ``reference`` at the same
    budget, seed for seed (no reference rows: an error naming the variants the study has)."""
    if not any(name == reference for name, _ in groups):
        raise SystemExit(f"--reference {reference}: the study has no such variant; it has "
                         f"{sorted({name for name, _ in groups})}")
    lines = ["", f"Against `{reference}`, seed for seed: each run beside the reference's run of the same training "
             "seed and budget, episode by episode on the same env seeds (initial states); the episodes only one "
             "of the two solved test the difference (two-sided exact McNemar test; '-': a run without "
             "per-episode results):", "",
             "| variant | train steps | seeds | 1 step: variant / reference | difference (points) | per seed "
             "| only variant / only reference solved (p) | 4 steps: difference (points) (p) |",
             "|---|---:|---:|---|---:|---|---|---|"]
    for (name, steps), rs in groups.items():
        if name == reference or (reference, steps) not in groups:
            continue
        one, four = (against_reference(rs, groups[(reference, steps)], k) for k in (1, 4))
        if one is None:
            continue
        pair = "-" if one["paired"] is None else "{} / {} (p = {:.2g})".format(*one["paired"])
        four_p = "" if four["paired"] is None else f" (p = {four['paired'][2]:.2g})"
        lines.append(f"| {name} | {steps} | {len(one['seeds'])} | {one['rate']:.1%} / {one['ref_rate']:.1%} | "
                     f"{100 * (one['rate'] - one['ref_rate']):+.1f} | "
                     f"{', '.join(f'{d:+.0f}' for d in one['per_seed'])} | {pair} | "
                     f"{100 * (four['rate'] - four['ref_rate']):+.1f}{four_p} |")
    return lines


def _episodes_measured(args, results: list[dict]) -> tuple[str, int, int]:
    """Episodes per cell and the first and last held-out env seed as the rows' evaluations ran them, so a
    ``--report-only`` run states the study's sizes, not its own flags' (rows without evaluations: the flags).
    Cells of different sizes read as "50-100"."""
    evals = [r[f"{k}-step"] for r in results for k in (1, 4)]
    counts = sorted({e["n_episodes"] for e in evals}) or [args.eval_episodes]
    seeds = [e["seeds"]["eval_seeds"] for e in evals if "seeds" in e]
    first = min((s[0] for s in seeds), default=_eval_seed(args))
    last = max((s[-1] for s in seeds), default=_eval_seed(args) + counts[-1] - 1)
    return (str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"), first, last


def write(out: Path, args, results: list[dict]) -> None:
    results.sort(key=lambda r: (r["variant"], r["train_steps"], r.get("train_seed", 0)))
    suffix = _seed_suffix(args)
    _backfill_episodes(out, suffix, results)
    (out / f"results{suffix}.json").write_text(json.dumps(results, indent=2, default=str))
    n, first, last = _episodes_measured(args, results)
    lines = [
        f"# BC study on {args.task}{_obs_label(args)}: {args.demos} demonstrations "
        f"(env seeds {args.seed}-{args.seed + args.demos - 1}), "
        f"batch {args.batch_size}, `lerobot-eval` over {n} held-out episodes per cell "
        f"(env seeds {first}-{last}), "
        "95% Wilson intervals. Train wall: elapsed time (other jobs may have shared the two cores); train CPU: "
        "user + system CPU time of the lerobot-train process (one torch thread; '-' where not recorded).", "",
        "| variant | overrides | train steps | train seed | train wall | train CPU | 1 step | 4 steps (same checkpoint) "
        "| 4 - 1 (points) |",
        "|---|---|---:|---:|---:|---:|---|---|---:|",
    ]
    for r in results:
        one, four = r["1-step"], r["4-step"]
        cell = [f"{e['success_rate']:.0%} [{e['ci95'][0]:.0%}, {e['ci95'][1]:.0%}]" for e in (one, four)]
        wall = f"{r['train_wall_s'] / 60:.1f} min" if r.get("train_wall_s") else "-"
        cpu = f"{r['train_cpu_s'] / 60:.1f} min" if r.get("train_cpu_s") else "-"
        lines.append(f"| {r['variant']} | {' '.join(r['overrides']) or '(defaults)'} | {r['train_steps']} | "
                     f"{r.get('train_seed', 0)} | {wall} | {cpu} | {cell[0]} | {cell[1]} | "
                     f"{100 * (four['success_rate'] - one['success_rate']):+.0f} |")
    lines += ["", "Pooled over training seeds (all episodes of a variant and budget together). Paired: both "
              "samplers of a checkpoint ran on the same env seeds, so the episodes only one of them solved test "
              "whether the 4 - 1 difference is more than chance (two-sided exact McNemar test; '-': a row "
              "without per-episode results):", "",
              "| variant | train steps | seeds | episodes | 1 step | 4 steps | 4 - 1 (points) "
              "| paired: only 4 / only 1 solved (exact McNemar p) |",
              "|---|---:|---:|---:|---|---|---:|---|"]
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in results:
        groups.setdefault((r["variant"], r["train_steps"]), []).append(r)
    groups = dict(sorted(groups.items()))
    for (name, steps), rs in groups.items():
        cells, rates = [], []
        for k in (1, 4):
            rate, lo, hi, n_ep = pooled(rs, k)
            rates.append(rate)
            cells.append(f"{rate:.1%} [{lo:.0%}, {hi:.0%}]")
        pair = paired(rs)
        pair_cell = "-" if pair is None else f"{pair[0]} / {pair[1]} (p = {pair[2]:.2g})"
        lines.append(f"| {name} | {steps} | {len(rs)} | {n_ep} | {cells[0]} | {cells[1]} | "
                     f"{100 * (rates[1] - rates[0]):+.1f} | {pair_cell} |")
    lines += _eval_variant_table(groups)
    if getattr(args, "reference", None):
        lines += _reference_table(groups, args.reference)
    (out / f"results{suffix}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    # plot titles name the observations too (the file names carry them in the study folder's name)
    title = args.task if args.obs_type == "state" else f"{args.task}, {args.image_size}x{args.image_size} camera"
    plot_pooled(out / f"one_vs_four_{args.task}{suffix}.png", groups, title)
    plot_learning_curves(out / f"learning_curve_{args.task}{suffix}.png", groups, title)
    plot_eval_variants(out / f"inference_{args.task}{suffix}.png", groups, title)


def _common_eval_variants(rows: list[dict]) -> list[str]:
    """The inference-time overrides (``EVAL_VARIANTS`` names, sorted) every run of ``rows`` was evaluated with."""
    return sorted(ev for ev in EVAL_VARIANTS if all(ev in r.get("eval_variants", {}) for r in rows))


def _eval_variant_table(groups: dict[tuple[str, int], list[dict]]) -> list[str]:
    """Markdown lines: pooled one-step success of each checkpoint group under every inference-time override
    all its runs were evaluated with (none: no lines)."""
    names = sorted({ev for rs in groups.values() for r in rs for ev in r.get("eval_variants", {})})
    if not names:
        return []
    lines = ["", "Inference-time overrides of the same checkpoints (1 step unless an override sets "
             "`num_inference_steps`, which then wins; pooled over training seeds; "
             "each column's `lerobot-eval` overrides: "
             + "; ".join(f"{ev}: `{' '.join(EVAL_VARIANTS[ev])}`" for ev in names) + "):", "",
             "| variant | train steps | seeds | 1 step (as trained) | " + " | ".join(names) + " |",
             "|---|---:|---:|---|" + "---|" * len(names)]
    for (name, steps), rs in groups.items():
        have = _common_eval_variants(rs)
        if not have:
            continue
        cells = []
        for k in (1, *names):
            if k != 1 and k not in have:
                cells.append("-")
                continue
            rate, lo, hi, _ = pooled(rs, k)
            cells.append(f"{rate:.1%} [{lo:.0%}, {hi:.0%}]")
        lines.append(f"| {name} | {steps} | {len(rs)} | " + " | ".join(cells) + " |")
    return lines


def plot_eval_variants(path: Path, groups: dict[tuple[str, int], list[dict]], task: str) -> Path | None:
    """Bars: pooled success of each checkpoint group as trained (1 and 4 steps) and under every
    inference-time override all its runs were evaluated with (no such group: no file)."""
    rows = []
    for (name, steps), rs in groups.items():
        have = _common_eval_variants(rs)
        if have:
            rows.append((f"{name}, {steps} steps, {len(rs)} seed(s)", rs, [1, 4, *have]))
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = max(6.4, 0.8 * max(len(keys) for _, _, keys in rows))
    fig, axes = plt.subplots(len(rows), 1, figsize=(width, 3.6 * len(rows)), dpi=120, squeeze=False)
    for ax, (label, rs, keys) in zip(axes[:, 0], rows, strict=True):
        pts = [pooled(rs, k) for k in keys]
        err = [[r - lo for r, lo, _, _ in pts], [hi - r for r, _, hi, _ in pts]]
        ax.bar(range(len(keys)), [p[0] for p in pts], yerr=err, capsize=3,
               color=["tab:blue" if k in (1, 4) else "tab:orange" for k in keys])
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels([f"as trained\n{k} step{'s' if k > 1 else ''}" if isinstance(k, int) else k.replace("_", "\n")
                            for k in keys], fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success (held-out seeds)")
        ax.set_title(f"{task}: {label}\nthe same checkpoints as trained (blue) and under inference-time "
                     "overrides (orange), 1 step unless named; 95% CI", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _evaluation(row: dict, k: int | str) -> dict:
    """The evaluation of ``row`` with ``k`` MeanFlow steps (an int) or under the inference-time override ``k``."""
    return row[f"{k}-step"] if isinstance(k, int) else row["eval_variants"][k]


def pooled(rows: list[dict], k: int | str) -> tuple[float, float, float, int]:
    """Success rate, Wilson interval and episode count of ``k``-step evaluations (or of the inference-time
    override ``k``, a name of ``EVAL_VARIANTS``) pooled over training seeds."""
    succ = sum(_evaluation(r, k)["successes"] for r in rows)
    n_ep = sum(_evaluation(r, k)["n_episodes"] for r in rows)
    lo, hi = reporting.wilson_interval(succ, n_ep)
    return succ / n_ep, lo, hi, n_ep


def plot_learning_curves(path: Path, groups: dict[tuple[str, int], list[dict]], task: str,
                         min_budgets: int = 3) -> Path | None:
    """Pooled 1- and 4-step success against training steps for every variant run at ``min_budgets`` or more
    budgets (none: no file)."""
    budgets: dict[str, list[int]] = {}
    for name, steps in groups:
        budgets.setdefault(name, []).append(steps)
    curves = {name: sorted(b) for name, b in budgets.items() if len(b) >= min_budgets}
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=120)
    for name, steps in curves.items():
        for k, style in ((1, "-"), (4, "--")):
            pts = [pooled(groups[(name, s)], k) for s in steps]
            err = [[r - lo for r, lo, _, _ in pts], [hi - r for r, _, hi, _ in pts]]
            ax.errorbar(steps, [p[0] for p in pts], yerr=err, ls=style, marker="o", ms=3, capsize=3,
                        label=f"{name}, {k} step{'s' if k > 1 else ''}")
    ax.set_xlabel("lerobot-train steps (each point its own run, cosine schedule to 0)")
    ax.set_ylabel("success (held-out seeds)")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{task}: BC learning curve (pooled over seeds, 95% CI)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_pooled(path: Path, groups: dict[tuple[str, int], list[dict]], task: str) -> None:
    """Grouped bars: pooled 1-step and 4-step success per variant and budget, with Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(groups)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(keys)), 3.8), dpi=120)
    for j, k in enumerate((1, 4)):
        rates, err = [], [[], []]
        for key in keys:
            rate, lo, hi, _ = pooled(groups[key], k)
            rates.append(rate)
            err[0].append(rate - lo)
            err[1].append(hi - rate)
        xs = [i + (j - 0.5) * 0.38 for i in range(len(keys))]
        ax.bar(xs, rates, width=0.38, yerr=err, capsize=3, label=f"{k} step{'s' if k > 1 else ''}")
    ax.set_xticks(range(len(keys)))
    crowded = len(keys) > 5  # side by side, the two-line labels of six or more bars run into each other
    ax.set_xticklabels([f"{name}\n{steps} steps, {len(groups[(name, steps)])} seed(s)" for name, steps in keys],
                       fontsize=7, rotation=30 if crowded else 0, ha="right" if crowded else "center")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (held-out seeds)")
    ax.set_title(f"{task}\n1 vs 4 MeanFlow steps of the same checkpoint (95% CI)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PickCube-v1")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--steps", default="3000", help="comma-separated training budgets (a learning curve)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--variants", default="default,logit_normal")
    p.add_argument("--eval-variants", default="",
                   help=f"comma-separated inference-time overrides to evaluate every checkpoint with as well "
                        f"(one step): {', '.join(EVAL_VARIANTS)}")
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--obs-type", default="state", choices=("state", "pixels_agent_pos"),
                   help="observations recorded, trained on and evaluated (pixels: the task's camera + state)")
    p.add_argument("--image-size", type=int, default=64, help="camera image side with --obs-type=pixels_agent_pos")
    p.add_argument("--seed", type=int, default=0, help="recording seed (evaluation: seed + 1,000,000)")
    p.add_argument("--train-seeds", default="0", help="comma-separated lerobot-train seeds")
    p.add_argument("--eval-seed", type=int, default=None,
                   help="first env seed of the evaluations (default: --seed + 1,000,000); another value confirms "
                        "a setting chosen on the default seeds on fresh ones (results_evalseed<N>.md)")
    p.add_argument("--reference", default=None,
                   help="a variant of the study (e.g. the defaults) to compare every other one with, seed for seed "
                        "and episode by episode (an extra table in results.md)")
    p.add_argument("--out", default="outputs/benchmarks/bc_study")
    p.add_argument("--list", action="store_true", help="print the variants and exit")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite results.md and the plot from the results.json in --out, run nothing")
    args = p.parse_args()
    if args.list:
        for k, v in VARIANTS.items():
            print(f"{k:28s} {' '.join(v) or '(defaults)'}")
        print("\ninference-time overrides (--eval-variants):")
        for k, v in EVAL_VARIANTS.items():
            print(f"{k:28s} {' '.join(v)}")
        return
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    if args.reference is not None and args.reference not in VARIANTS:
        raise SystemExit(f"unknown --reference {args.reference!r}; choose from {list(VARIANTS)}")
    args.eval_variants = [e for e in args.eval_variants.split(",") if e]
    unknown = [e for e in args.eval_variants if e not in EVAL_VARIANTS]
    if unknown:
        raise SystemExit(f"unknown --eval-variants {unknown}; choose from {list(EVAL_VARIANTS)}")
    args.eval_seed = reporting.held_out_seed(args.seed) if args.eval_seed is None else args.eval_seed
    out = study_dir(args)
    if args.report_only:
        write(out, args, json.loads((out / f"results{_seed_suffix(args)}.json").read_text()))
        return
    (out / "logs").mkdir(parents=True, exist_ok=True)
    data = out / "data"
    if not data.exists():
        reporting.run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}", f"--n_episodes={args.demos}",
                              f"--seed={args.seed}", "--only_success=true", f"--obs_type={args.obs_type}",
                              f"--image_size={args.image_size}"],
                             out / "logs" / "record.log", threads=1)
    jobs = [(n, int(s), int(seed)) for s in args.steps.split(",") for seed in args.train_seeds.split(",")
            for n in names]
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        results = list(pool.map(lambda job: run_variant(args, job[0], data, out, job[1], job[2]), jobs))
    previous = out / f"results{_seed_suffix(args)}.json"
    if previous.exists():  # keep the rows of earlier invocations (other variants / budgets / seeds)
        done = {(r["variant"], r["train_steps"], r.get("train_seed", 0)) for r in results}
        results = [r for r in json.loads(previous.read_text())
                   if (r["variant"], r["train_steps"], r.get("train_seed", 0)) not in done] + results
    write(out, args, results)


if __name__ == "__main__":
    main()
