"""Offline-to-online RL on mixed-quality data: one-step DMPO BC vs MeanFlow Q-learning (offline, + online) vs
TorchRL's FQLLoss (offline, + online), and the effect of best-of-K (K = 1, 5, 10) on success and latency.

    make bench-qlearn      # = .venv/bin/python examples/benchmarks/qlearning.py

Stages (each is skipped when its output exists, so an interrupted run continues):

1. ``dmpo-record --quality_mix=... --reward=sparse``: mixed-quality demonstrations (env seeds 0..N-1).
2. ``lerobot-train --policy.type=dmpo`` on them: the BC policy (its one-step score is the BC row).
3. ``dmpo-qlearn --algo=mfq`` from the BC checkpoint: ``--offline_steps`` gradient steps, then the same
   run continued online (``--resume``) for ``--online_env_steps`` env steps; the offline checkpoint is kept.
4. ``dmpo-qlearn --algo=fql`` (TorchRL's FQLLoss, MLPs from scratch): the BC stage's gradient steps plus the
   same offline steps (equal total gradient steps), then online for the same env steps.
5. Evaluation on ``--eval_episodes`` held-out episodes (env seeds 1,000,000+, disjoint from the recording
   and from the online envs): ``dmpo-qlearn``'s own evaluation at the end of each phase (best-of-K at
   K = 1, 5, 10 for MeanFlow Q-learning; FQL's student), ``lerobot-eval`` for the BC checkpoint and, as a
   cross-check that the saved checkpoint acts the same, for the final MeanFlow Q-learning checkpoint
   (best-of-K as saved). Wilson 95% intervals.
6. Latency: ms per action chunk for every row's policy, measured side by side in this process on the
   same observations (batch 1, one thread).

Writes ``results.json``, ``results.md`` and ``qlearning.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import torch

from lerobot_dmpo import reporting

OUT = Path("outputs/benchmarks/qlearning")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="FetchPickAndPlace-v4")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--quality_mix", default="expert=0.3,noisy=0.4,random=0.3")
    p.add_argument("--noise_std", type=float, default=0.5)
    p.add_argument("--bc_steps", type=int, default=3000)
    p.add_argument("--bc_batch", type=int, default=64)
    p.add_argument("--offline_steps", type=int, default=3000)
    p.add_argument("--online_env_steps", type=int, default=8000)
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--num_candidates", type=int, default=5)
    p.add_argument("--candidates", default="1,5,10", help="K values of the best-of-K study")
    p.add_argument("--eval_episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mfq_args", default="", help="extra dmpo-qlearn options for mfq (space separated)")
    p.add_argument("--fql_args", default="--critic_warmup_steps=0 --normalize_q_loss=false",
                   help="extra dmpo-qlearn options for fql (space separated; default: FQL's recipe, no warm-up)")
    p.add_argument("--jobs", type=int, default=2, help="mfq and fql run side by side when 2")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--overwrite", action="store_true")
    return p.parse_args()


def record(args, out: Path) -> Path:
    data = out / "data" / f"{args.task}_mixed"
    if not (data / "meta" / "info.json").exists():
        if data.exists():
            shutil.rmtree(data)
        reporting.run_logged(["dmpo-record", f"--task={args.task}", f"--root={data}", f"--n_episodes={args.episodes}",
                              f"--seed={args.seed}", f"--quality_mix={args.quality_mix}",
                              f"--noise_std={args.noise_std}", "--reward=sparse", "--progress=false"],
                             out / "logs" / "record.log", threads=1)
    return data


def bc(args, data: Path, out: Path) -> tuple[Path, float | None]:
    run_dir = out / "bc"
    ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"
    log = out / "logs" / "bc.log"
    if not ckpt.exists():
        if run_dir.exists():
            shutil.rmtree(run_dir)
        reporting.lerobot_train(data, run_dir, steps=args.bc_steps, batch_size=args.bc_batch, seed=args.seed,
                                log=log, threads=1)
    return ckpt, reporting.cpu_seconds(log.read_text(errors="replace"))


def qlearn_cmd(args, algo: str, ckpt: Path, data: Path, run_dir: Path, offline: int, online: int,
               extra: str) -> list[str]:
    return ["dmpo-qlearn", f"--algo={algo}", f"--checkpoint={ckpt}", f"--dataset_root={data}", f"--task={args.task}",
            f"--output_dir={run_dir}", f"--offline_steps={offline}", f"--online_env_steps={online}",
            f"--batch_size={args.batch_size}", f"--num_candidates={args.num_candidates}", f"--seed={args.seed}",
            f"--eval_episodes={args.eval_episodes}", "--eval_every=0", "--eval_at_start=false",
            f"--eval_candidates=[{args.candidates}]", f"--save_every={offline}", "--progress=false", *extra.split()]


def qlearn(args, algo: str, ckpt: Path, data: Path, out: Path, offline: int, extra: str) -> dict:
    """Offline run, its checkpoint copied aside, then the same run resumed online."""
    run_dir = out / algo
    offline_copy = out / f"{algo}_offline_checkpoint"
    logs = out / "logs"
    if not offline_copy.exists():
        if run_dir.exists():
            shutil.rmtree(run_dir)
        reporting.run_logged(qlearn_cmd(args, algo, ckpt, data, run_dir, offline, 0, extra),
                             logs / f"{algo}_offline.log", threads=1)
        shutil.copytree(run_dir / "checkpoints" / "last", offline_copy, symlinks=True)
        shutil.copy(run_dir / "summary.json", offline_copy / "summary.json")
    if not (run_dir / "online_summary.json").exists():
        reporting.run_logged(["dmpo-qlearn", "--resume=true", f"--output_dir={run_dir}",
                              f"--online_env_steps={args.online_env_steps}"], logs / f"{algo}_online.log", threads=1)
        shutil.copy(run_dir / "summary.json", run_dir / "online_summary.json")
    off = json.loads((offline_copy / "summary.json").read_text())
    on = json.loads((run_dir / "online_summary.json").read_text())
    cpu = {ph: reporting.cpu_seconds((logs / f"{algo}_{ph}.log").read_text(errors="replace")) for ph in ("offline", "online")}
    return {"offline": off, "online": on, "cpu_s": cpu, "offline_checkpoint": str(offline_copy),
            "online_checkpoint": on["checkpoint"]}


def lerobot_eval(args, ckpt: str, data: Path, out: Path, name: str, k: int | None) -> dict:
    from lerobot_dmpo.envs import get_task

    eval_dir = out / "eval" / name
    if (eval_dir / "eval_info.json").exists():
        info = reporting.read_eval_info(eval_dir)
    else:
        extra = [f"--policy.num_action_candidates={k}"] if k else []
        info = reporting.lerobot_eval(ckpt, suite=get_task(args.task).suite, task=args.task,
                                      n_episodes=args.eval_episodes, seed=reporting.held_out_seed(args.seed),
                                      out=eval_dir, log=out / "logs" / f"eval_{name}.log", threads=1, extra_args=extra)
    info["seeds"] = reporting.check_held_out(data, eval_dir)
    return info


@torch.no_grad()
def latency(ckpts: dict[str, tuple[str, int]], fql_run: Path | None, cfg_src: str, reps: int = 200) -> dict[str, float]:
    """ms per chunk (batch 1, one thread) for each LeRobot checkpoint at its K and for FQL's student."""
    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    torch.set_num_threads(1)
    out = {}
    for name, (path, k) in ckpts.items():
        policy = DMPOPolicy.from_pretrained(path).eval()
        policy.config.num_action_candidates = k
        d = policy.config.input_features["observation.state"].shape[0]
        obs = {"observation.state": torch.zeros(1, d)}
        for _ in range(10):
            policy.predict_action_chunk(obs)
        t0 = time.perf_counter()
        for _ in range(reps):
            policy.predict_action_chunk(obs)
        out[name] = 1000 * (time.perf_counter() - t0) / reps
    if fql_run is not None:
        from torchrl_ext.actors import DMPOActor
        from torchrl_ext.qlearn import QLearnConfig, make_fql_parts

        actor = DMPOActor.from_pretrained(cfg_src, num_steps=1)
        cfg = QLearnConfig(**{k: v for k, v in json.loads((fql_run / "qlearn_config.json").read_text()).items()})
        _, acting, _ = make_fql_parts(cfg, actor)
        from tensordict import TensorDict

        d = actor.config.input_features["observation.state"].shape[0]
        td = TensorDict({"observation.state": torch.zeros(1, d)}, [1])
        for _ in range(10):
            acting(td.clone())
        t0 = time.perf_counter()
        for _ in range(reps):
            acting(td.clone())
        out["fql"] = 1000 * (time.perf_counter() - t0) / reps
    return out


def _row(name: str, success: int, n: int, **kw) -> dict:
    lo, hi = reporting.wilson_interval(success, n)
    return {"method": name, "successes": success, "episodes": n, "success_rate": success / n, "ci95": [lo, hi], **kw}


def write(out: Path, args, rows: list[dict], meta: dict) -> None:
    (out / "results.json").write_text(json.dumps({"args": vars(args), "meta": meta, "rows": rows}, indent=2))
    lines = [f"# Offline-to-online RL on mixed data: {args.task}", "",
             f"Data: {meta['data']}. Held-out evaluation: {args.eval_episodes} episodes on env seeds "
             f"{meta['eval_seeds'][0]:,}-{meta['eval_seeds'][1]:,} (recording: seeds {args.seed}-"
             f"{args.seed + args.episodes - 1}; online envs: seeds from {args.seed + 10_000:,}).", "",
             "| method | gradient steps | env steps | success | 95% CI | NFE / chunk | ms / chunk | evaluated by |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = f"{r['ms_per_chunk']:.2f}" if r.get("ms_per_chunk") is not None else "-"
        lines.append(f"| {r['method']} | {r['grad_steps']:,} | {r['env_steps']:,} | {r['success_rate']:.0%} | "
                     f"[{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}] | {r['nfe']} | {ms} | {r['evaluator']} |")
    lines += ["", f"Sizes: {json.dumps(meta['sizes'])}", f"CPU seconds per stage: {json.dumps(meta['cpu_s'])}",
              f"Machine: {reporting.cpu_model()}"]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    reporting.plot_bars(out / "qlearning.png", [r["short"] for r in rows], [100 * r["success_rate"] for r in rows],
                        ylabel="held-out success (%)", title=f"{args.task}: mixed-quality data",
                        errors=[(100 * r["ci95"][0], 100 * r["ci95"][1]) for r in rows])


def main() -> None:
    args = parse_args()
    out = Path(args.out)
    if args.overwrite and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    data = record(args, out)
    bc_ckpt, bc_cpu = bc(args, data, out)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        mfq_f = pool.submit(qlearn, args, "mfq", bc_ckpt, data, out, args.offline_steps, args.mfq_args)
        fql_f = pool.submit(qlearn, args, "fql", bc_ckpt, data, out, args.bc_steps + args.offline_steps, args.fql_args)
        mfq, fql = mfq_f.result(), fql_f.result()
    ks = [int(k) for k in args.candidates.split(",")]
    n = args.eval_episodes
    rows = []
    bc_info = lerobot_eval(args, str(bc_ckpt), data, out, "bc", None)
    rows.append(_row("DMPO BC (one step)", bc_info["successes"], n, grad_steps=args.bc_steps, env_steps=0, nfe=1,
                     evaluator="lerobot-eval", key=("bc", 1), short="BC"))
    for phase in ("offline", "online"):
        ev = mfq[phase]["final_eval"]
        for k in ks:
            key = "eval" if k == args.num_candidates else f"eval_best_of_{k}"
            rows.append(_row(f"MeanFlow Q-learning {phase}, best-of-{k}", round(ev[f"{key}_success"] * n), n,
                             grad_steps=args.bc_steps + mfq[phase]["grad_steps"], env_steps=mfq[phase]["env_steps"],
                             nfe=k, evaluator="dmpo-qlearn", key=("mfq", k), short=f"MFQ {phase[:3]} K{k}"))
    info = lerobot_eval(args, mfq["online_checkpoint"], data, out, "mfq_online_saved", None)
    rows.append(_row(f"MeanFlow Q-learning online, saved checkpoint (best-of-{args.num_candidates})",
                     info["successes"], n, grad_steps=args.bc_steps + mfq["online"]["grad_steps"],
                     env_steps=mfq["online"]["env_steps"], nfe=args.num_candidates, evaluator="lerobot-eval",
                     key=("mfq", args.num_candidates), short=f"MFQ on K{args.num_candidates} (lerobot-eval)"))
    for phase in ("offline", "online"):
        ev = fql[phase]["final_eval"]
        rows.append(_row(f"FQL (TorchRL FQLLoss) {phase}", round(ev["eval_success"] * n), n,
                         grad_steps=fql[phase]["grad_steps"], env_steps=fql[phase]["env_steps"], nfe=1,
                         evaluator="dmpo-qlearn", key=("fql", 1), short=f"FQL {phase[:3]}"))
    lat_in = {"bc": (str(bc_ckpt), 1)}
    for k in ks:
        lat_in[f"mfq_k{k}"] = (str(Path(mfq["offline_checkpoint"]) / "pretrained_model"), k)
    lat = latency(lat_in, out / "fql", str(bc_ckpt))
    for r in rows:
        name, k = r.pop("key")
        r["ms_per_chunk"] = lat.get(name if name in ("bc", "fql") else f"mfq_k{k}")
    meta = {"data": json.loads((data / "meta" / "info.json").read_text()).get("total_episodes"),
            "eval_seeds": [reporting.held_out_seed(args.seed), reporting.held_out_seed(args.seed) + n - 1],
            "sizes": {"episodes": args.episodes, "quality_mix": args.quality_mix, "noise_std": args.noise_std,
                      "bc_steps": args.bc_steps, "bc_batch": args.bc_batch, "offline_steps": args.offline_steps,
                      "online_env_steps": args.online_env_steps, "batch_size": args.batch_size,
                      "num_candidates": args.num_candidates},
            "cpu_s": {"bc": bc_cpu, "mfq": mfq["cpu_s"], "fql": fql["cpu_s"]}, "latency_ms": lat}
    meta["data"] = f"{meta['data']} episodes ({args.quality_mix}, noisy std {args.noise_std}), sparse reward"
    write(out, args, rows, meta)


if __name__ == "__main__":
    main()
