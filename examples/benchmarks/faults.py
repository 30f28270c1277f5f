"""Faults survived and bad input refused: the scripted checks behind the README's fault table.

Everything runs the real programs on a real simulator (FetchReach-v4, a few recorded demos, a small
``dmpo`` network so the whole script takes minutes):

1. ``kill -9`` during ``lerobot-train --policy.type=dmpo`` right after a checkpoint, then
   ``lerobot-train --config_path=.../train_config.json --resume=true``: compared with an uninterrupted
   run of the same command (final weights, the loss lines after the resume point) and the files of
   the checkpoint it resumed from (unchanged).
2. ``kill -9`` during ``dmpo-finetune`` (PPO on FetchReach-v4 from that BC checkpoint), then
   ``dmpo-finetune --resume=true``: compared with an uninterrupted run (every metrics row, final weights).
3. Damaged files: each file of a checkpoint, of a fine-tuning state and of a LeRobotDataset, truncated
   to half its size (and, for JSON, a valid file with a field removed), loaded the way the CLIs load
   it; the table says whether loading was refused, whether the error names the file, and its first line.

Writes ``faults.json`` and ``faults.md`` under ``--out`` and prints the tables; exits non-zero if a
resumed run differs from the uninterrupted one or a damaged file loads.

    .venv/bin/python examples/benchmarks/faults.py --out outputs/benchmarks/faults
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from lerobot_dmpo import reporting

TASK = "FetchReach-v4"
SMALL_POLICY = ["--policy.hidden_dim=64", "--policy.num_blocks=1", "--policy.state_embed_dim=32",
                "--policy.time_embed_dim=16", "--policy.scheduler_warmup_steps=5"]


def _exe(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _train_cmd(data: Path, out: Path, steps: int, save_freq: int) -> list[str]:
    return [_exe("lerobot-train"), "--policy.type=dmpo", *SMALL_POLICY, "--policy.device=cpu",
            "--policy.push_to_hub=false", f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}",
            f"--output_dir={out}", f"--steps={steps}", "--batch_size=16", f"--save_freq={save_freq}",
            "--log_freq=10", "--num_workers=0", "--env_eval_freq=0", "--trackio.enable=false", "--seed=0"]


def _finetune_cmd(ckpt: Path, out: Path, iters: int) -> list[str]:
    return [_exe("dmpo-finetune"), f"--checkpoint={ckpt}", f"--task={TASK}", f"--output_dir={out}", "--num_envs=2",
            "--env_steps_per_batch=100", f"--total_env_steps={100 * iters}", "--minibatch_size=25",
            "--num_epochs=2", "--eval_every=2", "--eval_episodes=2", "--save_every=2", "--critic_warmup_iters=1",
            "--progress=false", "--seed=0"]


def _run(cmd: list[str], log: Path) -> None:
    reporting.run_logged(cmd, log, threads=1, verbose=False)


def _run_and_kill(cmd: list[str], log: Path, last: Path, target: str, timeout: float = 900) -> float:
    """Start ``cmd``, SIGKILL it as soon as ``last`` (a checkpoints/last symlink) resolves to ``target``;
    returns the seconds it ran."""
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        f.write(("$ " + " ".join(cmd) + "   # killed with SIGKILL after checkpoint " + target + "\n").encode())
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=reporting.cli_env(1))
        while proc.poll() is None:
            if last.is_symlink() and os.readlink(last) == target:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return time.perf_counter() - t0
            if time.perf_counter() - t0 > timeout:
                proc.kill()
                raise TimeoutError(f"{cmd[0]} did not write checkpoint {target} in {timeout} s")
            time.sleep(0.05)
    raise RuntimeError(f"{cmd[0]} finished (rc {proc.returncode}) before it could be killed; see {log}")


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _max_weight_diff(a: Path, b: Path) -> float:
    from safetensors.torch import load_file

    wa, wb = load_file(a), load_file(b)
    if wa.keys() != wb.keys():
        return float("inf")
    return max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa)


def _loss_lines(log: Path, after_step: int) -> list[tuple[int, float]]:
    rows = reporting.parse_train_log(log.read_text(errors="replace"))
    return [(int(r["step"]), r["loss"]) for r in rows if r["step"] > after_step]


# ----------------------------------------------------------------------------- 1. lerobot-train
def kill_lerobot_train(data: Path, out: Path) -> dict:
    steps, save_freq = 60, 20
    ref, run = out / "train_ref", out / "train_killed"
    _run(_train_cmd(data, ref, steps, save_freq), out / "logs" / "train_ref.log")
    killed_log, resumed_log = out / "logs" / "train_killed.log", out / "logs" / "train_resumed.log"
    secs = _run_and_kill(_train_cmd(data, run, steps, save_freq), killed_log, run / "checkpoints" / "last",
                         f"{save_freq:06d}")
    resumed_from = run / "checkpoints" / f"{save_freq:06d}"
    before = _hashes(resumed_from)
    _run([_exe("lerobot-train"), f"--config_path={run}/checkpoints/last/pretrained_model/train_config.json",
          "--resume=true"], resumed_log)
    after = _hashes(resumed_from)
    final = "checkpoints/last/pretrained_model/model.safetensors"
    diff = _max_weight_diff(ref / final, run / final)
    ref_losses, res_losses = _loss_lines(out / "logs" / "train_ref.log", save_freq), _loss_lines(resumed_log, 0)
    return {
        "check": "kill -9 during lerobot-train, then --resume=true",
        "killed_after_s": round(secs, 1), "resumed_from_step": save_freq, "steps": steps,
        "checkpoint_files_unchanged": before == after, "checkpoint_files": len(before),
        "final_weights_max_abs_diff": diff, "losses_uninterrupted": ref_losses, "losses_resumed": res_losses,
        "ok": before == after and diff == 0.0 and ref_losses == res_losses,
    }


# ----------------------------------------------------------------------------- 2. dmpo-finetune
def kill_dmpo_finetune(ckpt: Path, out: Path) -> dict:
    iters = 6
    ref, run = out / "ft_ref", out / "ft_killed"
    _run(_finetune_cmd(ckpt, ref, iters), out / "logs" / "ft_ref.log")
    secs = _run_and_kill(_finetune_cmd(ckpt, run, iters), out / "logs" / "ft_killed.log",
                         run / "checkpoints" / "last", "000002")
    rows_before_kill = (run / "metrics.jsonl").read_text().splitlines()
    before = _hashes(run / "checkpoints" / "000002")
    _run([_exe("dmpo-finetune"), "--resume=true", f"--output_dir={run}"], out / "logs" / "ft_resumed.log")
    after = _hashes(run / "checkpoints" / "000002")

    def rows(d: Path) -> list[dict]:
        return [{k: v for k, v in json.loads(line).items() if k not in ("wall_s", "fps")}
                for line in (d / "metrics.jsonl").read_text().splitlines()]

    ref_rows, run_rows = rows(ref), rows(run)
    kept = [json.loads(line) for line in rows_before_kill]
    final = "checkpoints/last/pretrained_model/model.safetensors"
    diff = _max_weight_diff(ref / final, run / final)
    differing = [r["iteration"] for r, s in zip(ref_rows, run_rows, strict=False) if r != s]
    return {
        "check": "kill -9 during dmpo-finetune, then --resume=true",
        "killed_after_s": round(secs, 1), "resumed_from_iteration": 2, "iterations": iters,
        "rows_logged_before_kill": len(kept), "checkpoint_files_unchanged": before == after,
        "metrics_rows": len(run_rows), "rows_differing_from_uninterrupted": differing,
        "same_number_of_rows": len(ref_rows) == len(run_rows), "final_weights_max_abs_diff": diff,
        "ok": before == after and not differing and len(ref_rows) == len(run_rows) and diff == 0.0,
    }


# ----------------------------------------------------------------------------- 3. damaged files
def _truncate(path: Path) -> str:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return f"truncated to {len(data) // 2} of {len(data)} bytes"


def _drop_json_field(path: Path) -> str:
    obj = json.loads(path.read_text())
    key = next(iter(obj))
    del obj[key]
    path.write_text(json.dumps(obj))
    return f"valid JSON without its {key!r} field"


def _drop_normalizer_step(path: Path) -> str:
    spec = json.loads(path.read_text())
    names = [st.get("registry_name") for st in spec["steps"]]
    spec["steps"] = [st for st in spec["steps"] if "normalizer" not in (st.get("registry_name") or "")]
    path.write_text(json.dumps(spec))
    return f"valid JSON without its {[n for n in names if 'normalizer' in n][0]} step"


def _load_checkpoint(path: Path) -> str:
    """What lerobot-eval does with --policy.path (policy, then its processors)."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_dmpo.modeling_dmpo import DMPOPolicy

    policy = DMPOPolicy.from_pretrained(str(path))
    make_pre_post_processors(policy.config, pretrained_path=str(path))
    return "loaded"


def _load_for_finetune(path: Path) -> str:
    """What dmpo-finetune --checkpoint does."""
    from torchrl_ext.actors import DMPOActor

    DMPOActor.from_pretrained(str(path))
    return "loaded"


def _load_training_state(path: Path) -> str:
    from torchrl_ext.training import load_training_state

    load_training_state(path / "training_state.pt")
    return "loaded"


def _load_dataset(root: Path) -> str:
    """What lerobot-train does with --dataset.root: open the dataset and read a batch from it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.processor_dmpo import make_dmpo_pre_post_processors

    ds = LeRobotDataset(f"local/{root.name}", root=root)
    for i in range(len(ds)):
        ds[i]
    features = dataset_to_policy_features(ds.meta.features)
    cfg = DMPOConfig(input_features={k: f for k, f in features.items() if k.startswith("observation.state")},
                     output_features={"action": features["action"]}, device="cpu")
    make_dmpo_pre_post_processors(cfg, ds.meta.stats)  # lerobot-train builds the processors from the stats
    return "loaded"


def _attempt(loader, target: Path, damaged: Path) -> dict:
    try:
        result = loader(target)
        return {"refused": False, "error": result, "names_file": False}
    except Exception as e:  # noqa: BLE001  (the point is to see what each loader raises)
        msg = f"{type(e).__name__}: {e}".splitlines()[0]
        names = damaged.name in str(e) or str(damaged) in str(e)
        return {"refused": True, "error": msg[:300], "names_file": names}


def damaged_files(bc_ckpt: Path, ft_ckpt: Path, data: Path, out: Path) -> list[dict]:
    rows = []
    work = out / "damaged"
    cases: list[tuple[str, Path, str, callable]] = []
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        cases.append(("checkpoint (lerobot-eval --policy.path)", bc_ckpt, name, _load_checkpoint))
    for f in sorted(bc_ckpt.glob("policy_*processor_step_*.safetensors")):
        cases.append(("checkpoint (lerobot-eval --policy.path)", bc_ckpt, f.name, _load_checkpoint))
    for name in ("config.json", "model.safetensors"):
        cases.append(("checkpoint (dmpo-finetune --checkpoint)", bc_ckpt, name, _load_for_finetune))
    cases.append(("fine-tuning state (dmpo-finetune --resume)", ft_ckpt, "training_state.pt", _load_training_state))
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet"):
        cases.append(("dataset (lerobot-train --dataset.root)", data, rel, _load_dataset))
    for f in sorted((data / "meta" / "episodes").rglob("*.parquet"))[:1]:
        cases.append(("dataset (lerobot-train --dataset.root)", data, str(f.relative_to(data)), _load_dataset))
    for f in sorted((data / "data").rglob("*.parquet"))[:1]:
        cases.append(("dataset (lerobot-train --dataset.root)", data, str(f.relative_to(data)), _load_dataset))
    for i, (what, src, rel, loader) in enumerate(cases):
        damages = [_truncate]
        if rel.endswith("processor.json"):
            damages.append(_drop_normalizer_step)
        elif rel.endswith(".json"):
            damages.append(_drop_json_field)
        for damage in damages:
            copy = work / f"{i:02d}_{damage.__name__}" / src.name
            shutil.copytree(src, copy)
            how = damage(copy / rel)
            res = _attempt(loader, copy, copy / rel)
            rows.append({"what": what, "file": rel, "damage": how, **res})
            print(f"  {rel:<45} {how:<40} -> {'refused' if res['refused'] else 'LOADED'}"
                  f"{'' if res['names_file'] else ' (file not named)'}: {res['error'][:120]}", flush=True)
    return rows


def write_tables(results: dict, out: Path) -> str:
    lines = ["| fault | what was checked | result |", "|---|---|---|"]
    t, f = results["lerobot_train"], results["dmpo_finetune"]
    lines.append(
        f"| `kill -9` during `lerobot-train` (after checkpoint {t['resumed_from_step']} of {t['steps']} steps), "
        f"`--resume=true` | final weights and loss lines vs an uninterrupted run; the checkpoint resumed from "
        f"| max weight difference {t['final_weights_max_abs_diff']:.3g}, loss lines "
        f"{'identical' if t['losses_uninterrupted'] == t['losses_resumed'] else 'differ'} "
        f"({len(t['losses_resumed'])} lines); its {t['checkpoint_files']} files "
        f"{'unchanged' if t['checkpoint_files_unchanged'] else 'CHANGED'} |")
    lines.append(
        f"| `kill -9` during `dmpo-finetune` (after checkpoint 2 of {f['iterations']} iterations), "
        f"`--resume=true` | every metrics row and the final weights vs an uninterrupted run; the checkpoint "
        f"resumed from | {f['metrics_rows']} rows, "
        f"{'all identical' if not f['rows_differing_from_uninterrupted'] else 'iterations ' + str(f['rows_differing_from_uninterrupted']) + ' differ'}"
        f" (timings excepted), max weight difference {f['final_weights_max_abs_diff']:.3g}; checkpoint files "
        f"{'unchanged' if f['checkpoint_files_unchanged'] else 'CHANGED'} |")
    table1 = "\n".join(lines)
    lines = ["| loaded as | file | damage | refused | error names the file | error (first line) |",
             "|---|---|---|---|---|---|"]
    for r in results["damaged"]:
        err = r["error"].replace("|", "\\|").replace(str(out), "…")
        lines.append(f"| {r['what']} | `{r['file']}` | {r['damage']} | {'yes' if r['refused'] else '**no**'} | "
                     f"{'yes' if r['names_file'] else 'no'} | {err[:160]} |")
    text = table1 + "\n\n" + "\n".join(lines) + "\n"
    (out / "faults.md").write_text(text)
    (out / "faults.json").write_text(json.dumps(results, indent=2))
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="outputs/benchmarks/faults")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--damaged-only", action="store_true",
                    help="re-run only the damaged-file checks in an existing --out (reuses 1 and 2)")
    args = ap.parse_args()
    if args.damaged_only:
        out = Path(args.out).resolve()
        previous = json.loads((out / "faults.json").read_text())
        train, ft = previous["lerobot_train"], previous["dmpo_finetune"]
        shutil.rmtree(out / "damaged", ignore_errors=True)
        data = out / "reach"
        bc = out / "train_ref" / "checkpoints" / "last" / "pretrained_model"
    else:
        out = reporting.prepare_output_dir(args.out, args.overwrite)
        from lerobot_dmpo.envs.record import record_dataset

        data = out / "reach"
        print(f"recording 5 {TASK} demos -> {data}", flush=True)
        record_dataset(TASK, data, 5, seed=0, progress=False)
        print("1. kill -9 during lerobot-train, resume", flush=True)
        train = kill_lerobot_train(data, out)
        print(json.dumps({k: v for k, v in train.items() if not k.startswith("losses")}), flush=True)
        bc = out / "train_ref" / "checkpoints" / "last" / "pretrained_model"
        print("2. kill -9 during dmpo-finetune, resume", flush=True)
        ft = kill_dmpo_finetune(bc, out)
        print(json.dumps(ft), flush=True)
    print("3. damaged files", flush=True)
    damaged = damaged_files(bc, out / "ft_ref" / "checkpoints" / "last", data, out)
    results = {"lerobot_train": train, "dmpo_finetune": ft, "damaged": damaged}
    print(write_tables(results, out))
    bad = [r for r in damaged if not r["refused"]]
    if not (train["ok"] and ft["ok"]) or bad:
        raise SystemExit(f"faults not survived: train ok={train['ok']}, finetune ok={ft['ok']}, "
                         f"damaged files that loaded: {[r['file'] for r in bad]}")


if __name__ == "__main__":
    main()
