#!/usr/bin/env python
"""The GPU path checked in one prepared run (``make gpu-check``; docs/gpu.md).

On a machine with a CUDA GPU, after ``make install`` (nothing else is installed), one command runs
these stages, each in its own process with its own timeout, all within ``--budget-s`` (470 s):

  env           torch's CUDA build and the CUDA wheels against constraints.txt, the GPU, its driver
  gpu_tests     pytest on the tests that are skipped without a GPU (physx_cuda ManiSkillVecEnv beside
                the CPU env, partial resets, the DMPO env stack and dmpo-finetune on it)
  latency       DMPO one-step chunk vs DDIM-10 / DDPM-100 of the same network, GPU and CPU, batch 1 / 256
  bc_step       one BC step (MeanFlow JVP / finite-difference target vs flow matching), GPU and CPU,
                batch 64 / 256
  record        dmpo-record: 10 PickCube-v1 expert demonstrations
  train         lerobot-train --policy.type=dmpo --policy.device=cuda, 200 steps on them
  eval          lerobot-eval of that checkpoint on PickCube-v1 (the policy on cuda)
  ppo_cpu       dmpo-finetune with the CPU collector (8 envs, one simulator each)
  ppo_gpu_256   dmpo-finetune --sim_backend=physx_cuda --num_envs=256 --device=cuda
  ppo_gpu_1024  the same with 1024 envs

A stage that fails or hangs costs only itself: the report records every stage's status, its time and
the tail of its log. Writes OUT/gpu_check.md and OUT/gpu_check.json (with OUT/logs/<stage>.log) and
prints one summary line last; exit status 0 when every stage ran ok (a missed goal is a finding, not
an error). Without CUDA it says so in one line and exits 0. ``--dry-run`` runs every stage on the CPU
at tiny sizes (the "GPU" column then runs on the CPU too and no goal is judged); tests/test_gpu_check.py
runs it in ``make test``.

    .venv/bin/python scripts/gpu_check.py --out outputs/gpu_check
    .venv/bin/python scripts/gpu_check.py --dry-run --out /tmp/gpu_check_dry

How the stages run: this process imports torch, LeRobot, TorchRL and ManiSkill once (without touching
CUDA), then forks one child per stage in its own process group (killed with its children at the
stage's timeout); each child initialises CUDA for itself. A CLI stage calls the installed console
script's entry point (``lerobot-train`` is ``lerobot.scripts.lerobot_train:main``) in its child with
that argv, which is what the console script runs, minus ~15-30 s of imports per program;
``--exec-clis`` runs the console scripts as separate programs instead. The timings reuse
examples/benchmarks/latency.py (``Method``, ``run_interleaved``, ``build_dmpo``, ``train_step``), loaded
from its file (examples/benchmarks is not a package; its siblings put it on sys.path instead).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import importlib.metadata
import importlib.util
import json
import math
import os
import platform
import re
import shlex
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
LATENCY_PY = ROOT / "examples" / "benchmarks" / "latency.py"
TASK, SUITE = "PickCube-v1", "maniskill"
BUDGET_S = 470.0  # the whole run, start-up included: under 8 minutes
MIN_STAGE_S = 10.0  # a stage with less budget left than this is skipped

# Goals judged when a GPU is present.
GOAL_ONE_STEP_MS = 1.0  # DMPO one-step chunk at batch 1 on the GPU, median
GOAL_DDIM_RATIO = 10.0  # DDIM-10 of the same network / DMPO one-step, GPU, batch 1
GOAL_COLLECTOR_RATIO = 20.0  # ManiSkill GPU-simulation collector / CPU collector, env steps per second

# The tests that are skipped without a GPU (pytest node ids, relative to the repository).
GPU_TESTS = (
    "tests/test_maniskill_vec.py::test_gpu_backend_many_envs_in_one_process",
    "tests/test_maniskill_vec.py::test_dmpo_finetune_on_the_gpu_simulation",
    "tests/test_maniskill_gpu.py",
)

# Imported once here, before the stages fork (a missing one is only noted: its stage then fails).
PRELOAD = ("numpy", "torch", "pytest", "lerobot.scripts.lerobot_train", "lerobot.scripts.lerobot_eval",
           "lerobot_dmpo.modeling_dmpo", "lerobot_dmpo.envs.record", "torchrl.collectors", "torchrl_ext.envs",
           "torchrl_ext.ppo", "torchrl_ext.maniskill_vec", "torchrl_ext.finetune", "matplotlib.pyplot")
# Preloaded in the dry run only: with a GPU each stage imports SAPIEN itself, so that whatever its native
# libraries set up at import (they hold the PhysX GPU / CUDA interop) is never inherited through fork().
PRELOAD_DRY_ONLY = ("mani_skill.envs",)

# Sizes of the real run and of the dry run. latency/bc repeats: per role, for (one-step, DDIM-10, DDPM-100).
SIZES: dict[str, dict[str, Any]] = {
    "gpu": dict(
        cpu_threads=2, rounds=5,
        latency_batches=(1, 256), latency_repeats={"gpu": (200, 40, 10), "cpu": (100, 10, 3)},
        latency_warmup=(20, 3, 1),
        bc_batches=(64, 256), bc_repeats={"gpu": 40, "cpu": 10}, bc_warmup=3,
        record_episodes=10, record_extra=("--only_success=true",),
        train_steps=200, train_batch=64, train_extra=(),
        eval_episodes=10, eval_extra=("--env.video_episodes=2",),
        ppo_cpu_envs=8, ppo_cpu_steps_per_batch=1024, ppo_gpu_envs=(256, 1024), ppo_decisions_per_env=8,
        ppo_iterations=3, ppo_extra=(),
    ),
    "dry": dict(
        cpu_threads=1, rounds=1,
        latency_batches=(1, 4), latency_repeats={"gpu": (3, 1, 1), "cpu": (3, 1, 1)}, latency_warmup=(1, 0, 0),
        bc_batches=(4, 8), bc_repeats={"gpu": 2, "cpu": 2}, bc_warmup=1,
        record_episodes=1, record_extra=("--max_episode_steps=20",),
        train_steps=4, train_batch=8,
        train_extra=("--policy.hidden_dim=32", "--policy.num_blocks=1", "--policy.state_embed_dim=16",
                     "--policy.time_embed_dim=8", "--policy.horizon=4", "--policy.n_obs_steps=1",
                     "--policy.n_action_steps=2", "--policy.scheduler_warmup_steps=1"),
        eval_episodes=1, eval_extra=("--env.episode_length=10", "--env.video_episodes=0"),
        ppo_cpu_envs=2, ppo_cpu_steps_per_batch=8, ppo_gpu_envs=(1, 2), ppo_decisions_per_env=2,
        ppo_iterations=2, ppo_extra=("--max_episode_steps=10", "--num_epochs=1", "--minibatch_size=4"),
    ),
}


@dataclasses.dataclass
class Ctx:
    out: Path
    dry_run: bool
    exec_clis: bool
    sizes: dict[str, Any]
    roles: dict[str, str]  # "gpu" / "cpu" -> the torch device that column runs on
    log: Path | None = None  # the running stage's log (in its child)
    commands: list[str] = dataclasses.field(default_factory=list)

    @property
    def accel(self) -> str:
        return self.roles["gpu"]


@dataclasses.dataclass
class Stage:
    name: str
    what: str
    timeout_s: float
    fn: Callable[[Ctx, dict], None]
    needs: tuple[str, ...] = ()


# ----------------------------------------------------------------------------------------- helpers


def _finite(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "item") and getattr(x, "ndim", None) == 0:
        return _finite(x.item())
    return x


def _median_after_first(values: list[float]) -> float:
    rest = values[1:] if len(values) > 1 else values
    return float(statistics.median(rest))


def _latency_module():
    """examples/benchmarks/latency.py as a module (registered in sys.modules: its dataclasses need it)."""
    name = "_dmpo_bench_latency"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, LATENCY_PY)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _entry_point(name: str) -> Callable[[], Any]:
    eps = importlib.metadata.entry_points(group="console_scripts", name=name)
    for ep in eps:
        return ep.load()
    raise RuntimeError(f"no console script {name!r} is installed (run `make install`)")


def run_cli(ctx: Ctx, name: str, args: list[str], *, check: bool = True) -> int:
    """Run console script ``name`` with ``args`` (in this stage's process, or as its own program with
    ``--exec-clis``); its output goes to the stage's log. Returns the exit status."""
    line = shlex.join([name, *args])
    ctx.commands.append(line)
    print(f"$ {line}", flush=True)
    if ctx.exec_clis:
        sys.stdout.flush()
        sys.stderr.flush()
        rc = subprocess.call([str(Path(sys.executable).parent / name), *args])
    else:
        fn = _entry_point(name)
        saved = sys.argv
        sys.argv = [name, *args]
        try:
            rc = fn()
        except SystemExit as e:
            rc = e.code
        finally:
            sys.argv = saved
            sys.stdout.flush()
            sys.stderr.flush()
        rc = 0 if rc is None else rc if isinstance(rc, int) else 1
    if check and rc != 0:
        raise RuntimeError(f"{name} exited with status {rc}")
    return rc


def _sync(device: str) -> Callable[[], None]:
    import torch

    return torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)


def _nvidia_smi() -> dict | None:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return {"error": str(e)}
    rows = [[c.strip() for c in ln.split(",")] for ln in out.stdout.strip().splitlines() if ln.strip()]
    return {"returncode": out.returncode, "gpus": [dict(zip(("name", "driver", "memory"), r, strict=False)) for r in rows],
            "stderr": out.stderr.strip()[-500:]}


def _pins() -> dict[str, str]:
    pins = {}
    for ln in (ROOT / "constraints.txt").read_text().splitlines():
        ln = ln.split("#", 1)[0].split(";", 1)[0].strip()
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([^\s]+)", ln)
        if m:
            pins[re.sub(r"[-_.]+", "-", m.group(1)).lower()] = m.group(2)
    return pins


# ------------------------------------------------------------------------------------------ stages


def stage_env(ctx: Ctx, res: dict) -> None:
    import torch

    pins = _pins()
    checked = {}
    for name, want in sorted(pins.items()):
        if name in ("torch", "torchvision", "torchrl", "lerobot", "mani-skill", "sapien") or \
                name.startswith(("nvidia-", "cuda-")):
            try:
                have = importlib.metadata.version(name)
            except importlib.metadata.PackageNotFoundError:
                have = None
            checked[name] = {"pinned": want, "installed": have, "ok": have == want}
    res["packages"] = checked
    res["mismatched"] = [k for k, v in checked.items() if not v["ok"]]
    res["python"] = platform.python_version()
    res["torch"] = torch.__version__
    res["torch_cuda_build"] = torch.version.cuda
    res["cudnn"] = torch.backends.cudnn.version()
    res["install_stamp"] = (Path(sys.prefix) / ".dmpo-installed").is_file()
    res["nvidia_smi"] = _nvidia_smi()
    res["cuda_available"] = bool(torch.cuda.is_available())
    problems, warns = [], []
    if res["mismatched"]:
        problems.append(f"installed versions differ from constraints.txt: {res['mismatched']}")
    if torch.version.cuda is None:
        (warns if ctx.dry_run else problems).append("this torch is a CPU-only build")
    if res["cuda_available"]:
        p = torch.cuda.get_device_properties(0)
        arch = f"sm_{p.major}{p.minor}"
        res["gpu"] = {"name": p.name, "capability": f"{p.major}.{p.minor}", "memory_gib": p.total_memory / 2**30,
                      "count": torch.cuda.device_count(), "arch": arch}
        res["arch_list"] = torch.cuda.get_arch_list()
        if arch not in res["arch_list"] and f"compute_{p.major}{p.minor}" not in res["arch_list"]:
            problems.append(f"torch {torch.__version__} has no kernels for {arch} (built for {res['arch_list']})")
        x = torch.randn(512, 512, device="cuda")
        res["cuda_matmul_finite"] = bool(torch.isfinite(x @ x).all())
        if not res["cuda_matmul_finite"]:
            problems.append("a CUDA matmul gave non-finite values")
    elif not ctx.dry_run:
        problems.append("torch sees no CUDA device")
    # ManiSkill's physx_cuda needs SAPIEN's PhysX GPU library, which `sapien.physx.enable_gpu()` downloads
    # (from the sapien-sim/physx-precompiled releases on GitHub) into ~/.sapien at the first GPU env;
    # `make install` does not fetch it, so a machine without network fails the GPU-simulation stages.
    try:
        import sapien.physx

        lib = Path.home() / ".sapien" / "physx" / sapien.physx.version() / "libPhysXGpu_64.so"
        res["physx_gpu_library"] = {"path": lib, "present": lib.is_file()}
        if not lib.is_file():
            warns.append(f"SAPIEN's PhysX GPU library {lib} is missing: sapien downloads it at the first physx_cuda "
                         "env (this fails without network)")
    except Exception as e:  # noqa: BLE001
        res["physx_gpu_library"] = {"error": f"{type(e).__name__}: {e}"}
    res["vulkan_icds"] = sorted(str(p) for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")
                                for p in Path(d).glob("*.json"))
    smi = res["nvidia_smi"] or {}
    for g in smi.get("gpus", []):
        major = g.get("driver", "").split(".")[0]
        if major.isdigit() and (torch.version.cuda or "").startswith("13") and int(major) < 580:
            warns.append(f"driver {g['driver']} is older than CUDA 13 builds of torch need (R580 or newer)")
    res["warnings"] = warns
    if problems:
        raise RuntimeError("; ".join(problems))


def stage_gpu_tests(ctx: Ctx, res: dict) -> None:
    import xml.etree.ElementTree as ET

    xml = ctx.out / "pytest_gpu.xml"
    rc = run_cli(ctx, "pytest", [*GPU_TESTS, "-q", "-rs", "-p", "no:cacheprovider", f"--junitxml={xml}"],
                 check=False)
    res["pytest_exit_code"] = rc
    tests = []
    if xml.is_file():
        for case in ET.parse(xml).getroot().iter("testcase"):
            outcome, message = "passed", ""
            for tag in ("failure", "error", "skipped"):
                el = case.find(tag)
                if el is not None:
                    outcome, message = ("failed" if tag == "failure" else tag), (el.get("message") or "")[:300]
                    break
            tests.append({"id": f"{case.get('classname')}::{case.get('name')}", "outcome": outcome,
                          "seconds": float(case.get("time") or 0.0), "message": message})
    res["tests"] = tests
    res["counts"] = {k: sum(t["outcome"] == k for t in tests) for k in ("passed", "failed", "error", "skipped")}
    if rc != 0 or not tests:
        raise RuntimeError(f"pytest exited with {rc}: {res['counts']}")
    if not ctx.dry_run and res["counts"]["skipped"]:
        raise RuntimeError(f"{res['counts']['skipped']} GPU test(s) were skipped on a CUDA machine")


def stage_latency(ctx: Ctx, res: dict) -> None:
    import torch

    lat = _latency_module()
    sz = ctx.sizes
    torch.set_num_threads(sz["cpu_threads"])
    args = lat.parse_args(["--threads", str(sz["cpu_threads"])])  # latency.py's PickCube-like shapes
    samplers = (("DMPO one-step", {"num_inference_steps": 1}, 1),
                ("DDIM-10, same network", {"generator": "diffusion", "diffusion_sampler": "ddim",
                                           "num_inference_steps": 10}, 10),
                ("DDPM-100, same network", {"generator": "diffusion", "diffusion_sampler": "ddpm",
                                            "num_inference_steps": 100}, 100))
    methods, keys = [], []
    for role, dev in ctx.roles.items():
        sync = _sync(dev)
        for i, (label, kw, nfe) in enumerate(samplers):
            pol = lat.build_dmpo(args, **kw).eval().to(dev)
            params = lat.count_params(pol.model)
            for b in sz["latency_batches"]:
                obs = {"observation.state": torch.randn(b, args.n_obs_steps, args.state_dim, device=dev)}

                def fn(pol=pol, obs=obs, sync=sync):
                    pol.predict_action_chunk(obs)
                    sync()

                methods.append(lat.Method(f"{label} | {role} | batch {b}", fn, params, nfe,
                                          sz["latency_repeats"][role][i], sz["latency_warmup"][i]))
                keys.append((label, nfe, role, dev, b))
    with torch.inference_mode():
        lat.run_interleaved(methods, sz["rounds"], desc="latency", progress=False)
    rows = []
    for m, (label, nfe, role, dev, b) in zip(methods, keys, strict=True):
        rows.append({"sampler": label, "nfe": nfe, "role": role, "device": dev, "batch": b, "params": m.params,
                     **m.stats()})
    for r in rows:
        base = next(x for x in rows if x["nfe"] == 1 and x["role"] == r["role"] and x["batch"] == r["batch"])
        cpu = next(x for x in rows if x["nfe"] == r["nfe"] and x["role"] == "cpu" and x["batch"] == r["batch"])
        r["ratio_vs_one_step"] = r["median_ms"] / base["median_ms"]
        r["gpu_speedup"] = cpu["median_ms"] / r["median_ms"] if r["role"] == "gpu" else None
        r["us_per_sample"] = r["median_ms"] * 1e3 / r["batch"]
    res["rows"] = rows
    res["shapes"] = {"state_dim": args.state_dim, "action_dim": args.action_dim, "horizon": args.horizon,
                     "n_obs_steps": args.n_obs_steps}
    res["cpu_threads"] = torch.get_num_threads()
    res["same_network_params"] = sorted({r["params"] for r in rows})


def stage_bc_step(ctx: Ctx, res: dict) -> None:
    import torch

    lat = _latency_module()
    sz = ctx.sizes
    torch.set_num_threads(sz["cpu_threads"])
    args = lat.parse_args(["--threads", str(sz["cpu_threads"])])
    variants = (("MeanFlow, JVP target", {"target_method": "jvp"}),
                ("MeanFlow, finite-difference target", {"target_method": "finite_difference"}),
                ("plain flow matching", {"generator": "flow_matching"}))
    methods, keys = [], []
    for role, dev in ctx.roles.items():
        sync = _sync(dev)
        for b in sz["bc_batches"]:
            gen = torch.Generator().manual_seed(0)
            batch = {"observation.state": torch.randn(b, args.n_obs_steps, args.state_dim, generator=gen).to(dev),
                     "action": (torch.rand(b, args.horizon, args.action_dim, generator=gen) * 2 - 1).to(dev)}
            for label, kw in variants:
                policy = lat.build_dmpo(args, **kw).train().to(dev)  # moved before its optimiser is built
                train_step = lat.train_step(policy)  # lerobot-train's update_policy, as latency.py times it

                def step(train_step=train_step, batch=batch, sync=sync):
                    train_step(batch)
                    sync()

                methods.append(lat.Method(f"{label} | {role} | batch {b}", step, lat.count_params(policy.model), "-",
                                          sz["bc_repeats"][role], sz["bc_warmup"]))
                keys.append((label, role, dev, b))
    lat.run_interleaved(methods, sz["rounds"], desc="bc step", progress=False)
    rows = [{"method": label, "role": role, "device": dev, "batch": b, "params": m.params, **m.stats()}
            for m, (label, role, dev, b) in zip(methods, keys, strict=True)]
    for r in rows:
        fm = next(x for x in rows if x["method"] == "plain flow matching" and x["role"] == r["role"]
                  and x["batch"] == r["batch"])
        cpu = next(x for x in rows if x["method"] == r["method"] and x["role"] == "cpu" and x["batch"] == r["batch"])
        r["ratio_vs_flow_matching"] = r["median_ms"] / fm["median_ms"]
        r["gpu_speedup"] = cpu["median_ms"] / r["median_ms"] if r["role"] == "gpu" else None
        r["samples_per_s"] = r["batch"] / (r["median_ms"] / 1e3)
    res["rows"] = rows
    res["cpu_threads"] = torch.get_num_threads()


def _data_root(ctx: Ctx) -> Path:
    return ctx.out / "data" / "pick"


def _train_ckpt(ctx: Ctx) -> Path:
    return ctx.out / "train" / "checkpoints" / "last" / "pretrained_model"


def stage_record(ctx: Ctx, res: dict) -> None:
    root = _data_root(ctx)
    n = ctx.sizes["record_episodes"]
    t0 = time.perf_counter()
    run_cli(ctx, "dmpo-record", [f"--task={TASK}", f"--root={root}", f"--n_episodes={n}", "--seed=0",
                                 "--progress=false", *ctx.sizes["record_extra"]])
    res["seconds_cli"] = time.perf_counter() - t0
    info = json.loads((root / "meta" / "info.json").read_text())
    res.update(task=TASK, root=root, episodes_attempted=n, episodes=info["total_episodes"],
               frames=info["total_frames"])
    if not info["total_episodes"]:
        raise RuntimeError("dmpo-record kept no episode")


def stage_train(ctx: Ctx, res: dict) -> None:
    from lerobot_dmpo import reporting

    sz = ctx.sizes
    steps = sz["train_steps"]
    cmd = reporting.lerobot_train_command(_data_root(ctx), ctx.out / "train", steps=steps, batch_size=sz["train_batch"],
                                          seed=0, log_freq=max(1, steps // 10), extra_args=sz["train_extra"])
    cmd = [f"--policy.device={ctx.accel}" if c == "--policy.device=cpu" else c for c in cmd]
    t0 = time.perf_counter()
    run_cli(ctx, cmd[0], cmd[1:])
    res["seconds_cli"] = time.perf_counter() - t0
    rows = reporting.parse_train_log(ctx.log.read_text(errors="replace"))
    ckpt = _train_ckpt(ctx)
    if not (ckpt / "model.safetensors").is_file():
        raise RuntimeError(f"no checkpoint at {ckpt}")
    res.update(device=ctx.accel, steps=steps, batch_size=sz["train_batch"], checkpoint=ckpt, log_rows=rows)
    if not rows:
        raise RuntimeError("no lerobot-train log line parsed")
    res["first_loss"], res["last_loss"], res["last_step"] = rows[0]["loss"], rows[-1]["loss"], int(rows[-1]["step"])
    for key in ("updt_s", "data_s"):
        vals = [r[key] for r in rows if key in r]
        res[f"median_{key}"] = _median_after_first(vals) if vals else None
    if res.get("median_updt_s"):
        res["samples_per_s"] = sz["train_batch"] / (res["median_updt_s"] + (res.get("median_data_s") or 0.0))
    if not all(math.isfinite(r["loss"]) for r in rows):
        raise RuntimeError("non-finite training loss")


def stage_eval(ctx: Ctx, res: dict) -> None:
    from lerobot_dmpo import reporting
    from lerobot_dmpo.envs.tasks import held_out_seed

    n, out = ctx.sizes["eval_episodes"], ctx.out / "eval"
    t0 = time.perf_counter()
    run_cli(ctx, "lerobot-eval", [f"--policy.path={_train_ckpt(ctx)}", f"--env.type={SUITE}", f"--env.task={TASK}",
                                  f"--eval.n_episodes={n}", "--eval.batch_size=1", f"--policy.device={ctx.accel}",
                                  f"--output_dir={out}", f"--seed={held_out_seed(0)}", *ctx.sizes["eval_extra"]])
    res["seconds_cli"] = time.perf_counter() - t0
    info = reporting.read_eval_info(out)
    res.update(device=ctx.accel, **{k: info[k] for k in ("success_rate", "n_episodes", "successes", "avg_sum_reward")})
    if info["n_episodes"] != n:
        raise RuntimeError(f"lerobot-eval ran {info['n_episodes']} episodes, asked for {n}")


def _ppo_checkpoint(ctx: Ctx, name: str) -> tuple[Path, str]:
    """The train stage's checkpoint, or (when that stage failed) a randomly initialised one at the defaults."""
    ckpt = _train_ckpt(ctx)
    if (ckpt / "model.safetensors").is_file():
        return ckpt, "the train stage's checkpoint"
    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.envs import maniskill as ms
    from torchrl_ext.testing import tiny_dmpo_policy

    control_mode, state_dim = ms._TASKS[TASK][:2]
    defaults = {f.name: f.default for f in dataclasses.fields(DMPOConfig)
                if f.name in ("hidden_dim", "num_blocks", "n_obs_steps", "horizon", "n_action_steps",
                              "state_embed_dim", "time_embed_dim")}
    fallback = ctx.out / f"{name}_checkpoint"
    for obj in tiny_dmpo_policy(state_dim, ms._ACTION_DIM[control_mode], **defaults):
        obj.save_pretrained(fallback)
    return fallback, "random initialisation at the DMPOConfig defaults (the train stage left no checkpoint)"


def _ppo(ctx: Ctx, res: dict, name: str, *, gpu_sim: bool, num_envs: int) -> None:
    sz = ctx.sizes
    ckpt, source = _ppo_checkpoint(ctx, name)
    n_exec = int(json.loads((ckpt / "config.json").read_text())["n_action_steps"])
    per_batch = num_envs * n_exec * sz["ppo_decisions_per_env"] if gpu_sim else sz["ppo_cpu_steps_per_batch"]
    real_gpu = gpu_sim and not ctx.dry_run
    sim, device = ("physx_cuda", "cuda") if real_gpu else ("cpu", "cpu")
    out = ctx.out / name
    t0 = time.perf_counter()
    run_cli(ctx, "dmpo-finetune", [
        f"--checkpoint={ckpt}", f"--task={TASK}", f"--output_dir={out}", f"--num_envs={num_envs}",
        f"--sim_backend={sim}", f"--device={device}", f"--env_steps_per_batch={per_batch}",
        f"--total_env_steps={per_batch * sz['ppo_iterations']}", "--eval_every=0", "--eval_episodes=1",
        "--save_every=0", "--progress=false", "--critic_warmup_iters=1", "--seed=0", *sz["ppo_extra"]])
    res["seconds_cli"] = time.perf_counter() - t0
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines() if ln.strip()]
    its = [r for r in rows if "fps" in r]
    if not its:
        raise RuntimeError("dmpo-finetune logged no iteration")
    prev, steps = 0, []
    for r in its:
        steps.append(r["env_steps"] - prev)
        prev = r["env_steps"]
    collect = [s / max(r["collect_s"], 1e-9) for s, r in zip(steps, its, strict=True)]
    res.update(checkpoint=ckpt, checkpoint_source=source, sim_backend=sim, device=device, num_envs=num_envs,
               env_steps_per_batch=per_batch, iterations=len(its), env_steps=its[-1]["env_steps"],
               ppo_env_steps_per_s=_median_after_first([r["fps"] for r in its]),
               collector_env_steps_per_s=_median_after_first(collect),
               collect_s=_median_after_first([r["collect_s"] for r in its]),
               update_s=_median_after_first([r["update_s"] for r in its]),
               per_iteration=[{k: r.get(k) for k in ("env_steps", "fps", "collect_s", "update_s")} for r in its],
               dry_run_substitute=gpu_sim and ctx.dry_run)


def _ppo_stage(name: str, *, gpu_sim: bool, index: int = 0) -> Callable[[Ctx, dict], None]:
    def fn(ctx: Ctx, res: dict) -> None:
        envs = ctx.sizes["ppo_gpu_envs"][index] if gpu_sim else ctx.sizes["ppo_cpu_envs"]
        _ppo(ctx, res, name, gpu_sim=gpu_sim, num_envs=envs)
    return fn


STAGES = (
    Stage("env", "torch's CUDA build and the CUDA wheels against constraints.txt; the GPU and its driver", 60,
          stage_env),
    Stage("gpu_tests", "pytest on the tests skipped without a GPU", 150, stage_gpu_tests),
    Stage("latency", "DMPO one-step chunk vs DDIM-10 / DDPM-100 of the same network, GPU and CPU", 75, stage_latency),
    Stage("bc_step", "BC step: MeanFlow JVP / finite-difference target vs flow matching, GPU and CPU", 60,
          stage_bc_step),
    Stage("record", f"dmpo-record: {TASK} expert demonstrations", 60, stage_record),
    Stage("train", "lerobot-train --policy.type=dmpo on the GPU", 90, stage_train, needs=("record",)),
    Stage("eval", f"lerobot-eval of that checkpoint on {TASK}", 60, stage_eval, needs=("train",)),
    Stage("ppo_cpu", "dmpo-finetune, the CPU collector", 60, _ppo_stage("ppo_cpu", gpu_sim=False)),
    Stage("ppo_gpu_256", "dmpo-finetune --sim_backend=physx_cuda, 256 envs", 75,
          _ppo_stage("ppo_gpu_256", gpu_sim=True, index=0)),
    Stage("ppo_gpu_1024", "dmpo-finetune --sim_backend=physx_cuda, 1024 envs", 90,
          _ppo_stage("ppo_gpu_1024", gpu_sim=True, index=1)),
)


# ----------------------------------------------------------------------------------- process model


def _child(ctx: Ctx, stage: Stage, log: Path, result_path: Path) -> None:
    """In the forked child: run the stage with its output in ``log``, write its result, exit."""
    code = 1
    try:
        os.setpgid(0, 0)
        os.environ.pop("PYTORCH_NVML_BASED_CUDA_CHECK", None)  # set in the parent only (see main)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        ctx.log, ctx.commands = log, []
        res: dict = {}
        t0 = time.perf_counter()
        try:
            stage.fn(ctx, res)
            payload = {"status": "ok", "error": None}
            code = 0
        except BaseException as e:  # noqa: BLE001  (SystemExit / KeyboardInterrupt of a CLI included)
            traceback.print_exc()
            payload = {"status": "failed", "error": f"{type(e).__name__}: {e}"[:3000]}
        payload.update(seconds_in_stage=time.perf_counter() - t0, commands=ctx.commands, result=res)
        tmp = result_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(_finite(payload), indent=1, default=str) + "\n")
        os.replace(tmp, result_path)
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _kill_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def run_stage(ctx: Ctx, stage: Stage, timeout: float) -> dict:
    log = ctx.out / "logs" / f"{stage.name}.log"
    result_path = ctx.out / "stages" / f"{stage.name}.json"
    sys.stdout.flush()
    sys.stderr.flush()
    t0 = time.monotonic()
    with warnings.catch_warnings():
        # Python warns that fork() in a process with (native) threads may deadlock: the threads here are
        # idle library pools (OpenBLAS, Arrow) with fork handlers, as in a forking DataLoader.
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:
        _child(ctx, stage, log, result_path)
    try:
        os.setpgid(pid, pid)
    except OSError:
        pass  # the child set it already (or has exited)
    ended, wstatus, usage = None, 0, None
    while ended is None:
        done, wstatus, usage = os.wait4(pid, os.WNOHANG)
        if done:
            ended = "exit"
        elif time.monotonic() - t0 > timeout:
            _kill_group(pid, signal.SIGTERM)
            for _ in range(50):
                done, wstatus, usage = os.wait4(pid, os.WNOHANG)
                if done:
                    break
                time.sleep(0.1)
            else:
                _kill_group(pid, signal.SIGKILL)
                _, wstatus, usage = os.wait4(pid, 0)
            ended = "timeout"
        else:
            time.sleep(0.1)
    _kill_group(pid, signal.SIGKILL)  # whatever the stage left running in its group
    seconds = time.monotonic() - t0
    entry: dict = {"status": "crashed", "error": None, "result": {}, "commands": []}
    if result_path.is_file():
        entry.update(json.loads(result_path.read_text()))
    if ended == "timeout":
        entry.update(status="timeout", error=f"killed at its timeout of {timeout:.0f} s")
    elif not result_path.is_file():
        code = os.waitstatus_to_exitcode(wstatus)
        entry["error"] = f"the stage's process ended ({'signal ' + str(-code) if code < 0 else 'exit ' + str(code)}) " \
                         "without a result"
    # CPU seconds of the stage's process and the children it waited for (not those killed with its group)
    cpu_s = usage.ru_utime + usage.ru_stime if usage is not None else None
    entry.update(seconds=seconds, cpu_s=cpu_s, timeout_s=timeout, log=str(log.relative_to(ctx.out)), what=stage.what)
    if entry["status"] != "ok":
        tail = log.read_text(errors="replace").splitlines()[-25:] if log.is_file() else []
        entry["log_tail"] = tail
    return entry


def _probe_cuda() -> dict:
    """torch's view of CUDA, asked in a forked child so that this process never initialises CUDA."""
    r, w = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:
        os.close(r)
        info: dict = {}
        try:
            import torch

            os.environ.pop("PYTORCH_NVML_BASED_CUDA_CHECK", None)
            info = {"available": bool(torch.cuda.is_available()), "torch": torch.__version__,
                    "cuda_build": torch.version.cuda}
            if info["available"]:
                info["name"] = torch.cuda.get_device_name(0)
                info["count"] = torch.cuda.device_count()
        except BaseException as e:  # noqa: BLE001
            info = {"available": False, "error": f"{type(e).__name__}: {e}"}
        os.write(w, json.dumps(info).encode())
        os._exit(0)
    os.close(w)
    chunks = []
    while chunk := os.read(r, 65536):
        chunks.append(chunk)
    os.close(r)
    os.waitpid(pid, 0)
    try:
        return json.loads(b"".join(chunks) or b"{}")
    except ValueError:
        return {"available": False, "error": "the probe returned nothing"}


# ------------------------------------------------------------------------------------------ report


def _gpu_cpu_pairs(rows: list[dict], keys: tuple[str, ...]):
    """Each GPU row with the CPU row of the same ``keys`` (a timing table's two columns)."""
    for r in (x for x in rows if x["role"] == "gpu"):
        yield r, next(x for x in rows if x["role"] == "cpu" and all(x[k] == r[k] for k in keys))


def _fmt(x: float | None, unit: str = "") -> str:
    if x is None or not isinstance(x, int | float) or not math.isfinite(x):
        return "-"
    s = f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3f}"
    return s + unit


def goals(report: dict) -> list[dict]:
    st = report["stages"]
    judged = not report["dry_run"]
    out = []
    lat = st.get("latency", {}).get("result", {}).get("rows") or []
    one = next((r for r in lat if r["role"] == "gpu" and r["nfe"] == 1 and r["batch"] == 1), None)
    ddim = next((r for r in lat if r["role"] == "gpu" and r["nfe"] == 10 and r["batch"] == 1), None)
    v1 = one["median_ms"] if one and st["latency"]["status"] == "ok" else None
    v2 = ddim["median_ms"] / one["median_ms"] if one and ddim and st["latency"]["status"] == "ok" else None
    out.append({"goal": f"DMPO one-step chunk, batch 1, GPU: median <= {GOAL_ONE_STEP_MS:g} ms", "value": v1,
                "unit": "ms", "threshold": GOAL_ONE_STEP_MS, "passed": None if v1 is None else v1 <= GOAL_ONE_STEP_MS})
    out.append({"goal": f"DDIM-10 of the same network / DMPO one-step, batch 1, GPU: >= {GOAL_DDIM_RATIO:g}x",
                "value": v2, "unit": "x", "threshold": GOAL_DDIM_RATIO,
                "passed": None if v2 is None else v2 >= GOAL_DDIM_RATIO})
    cpu = st.get("ppo_cpu", {})
    gpu = next((st[n] for n in ("ppo_gpu_1024", "ppo_gpu_256") if st.get(n, {}).get("status") == "ok"), None)
    v3, which = None, None
    if gpu and cpu.get("status") == "ok":
        v3 = gpu["result"]["collector_env_steps_per_s"] / cpu["result"]["collector_env_steps_per_s"]
        which = f"{gpu['result']['num_envs']} envs"
    out.append({"goal": f"GPU-simulation collector / CPU collector, env steps per second: >= {GOAL_COLLECTOR_RATIO:g}x",
                "value": v3, "unit": "x", "threshold": GOAL_COLLECTOR_RATIO, "note": which,
                "passed": None if v3 is None else v3 >= GOAL_COLLECTOR_RATIO})
    for g in out:
        g["judged"] = judged and g["passed"] is not None
        if not judged:
            g["passed"] = None
    return out


def _verdict(g: dict) -> str:
    if g["judged"]:
        return "PASS" if g["passed"] else "FAIL"
    return "not judged (dry run)" if g["value"] is not None else "no value (its stage is not ok or did not run)"


def summary_line(report: dict) -> str:
    st = report["stages"]
    ok = sum(s["status"] == "ok" for s in st.values())
    parts = [f"gpu-check{' [dry run, CPU only]' if report['dry_run'] else ''}: {ok}/{len(st)} stages ok in "
             f"{report['meta']['wall_s']:.0f} s", report["meta"].get("gpu") or "no GPU"]
    for g, label in zip(report["goals"], ("one-step b1", "DDIM-10/one-step", "GPU-sim/CPU collector"), strict=True):
        parts.append(f"{label} {_fmt(g['value'], ' ' + g['unit'] if g['unit'] == 'ms' else g['unit'])} "
                     f"({_verdict(g)})")
    bad = [n for n, s in st.items() if s["status"] != "ok"]
    if bad:
        parts.append("not ok: " + ", ".join(f"{n} ({st[n]['status']})" for n in bad))
    parts.append(f"report {report['meta']['report_md']}")
    return " | ".join(parts)


def write_markdown(report: dict, path: Path) -> None:
    st, meta = report["stages"], report["meta"]
    gpu_label = "GPU" if not report["dry_run"] else "'GPU' column (on the CPU: dry run)"
    L = [f"# GPU check{' (dry run: CPU only, tiny sizes; not a measurement)' if report['dry_run'] else ''}", "",
         f"- command: `{meta['command']}`", f"- date: {meta['date']}, host {meta['host']}",
         f"- GPU: {meta.get('gpu') or 'none'}; driver {meta.get('driver') or '-'}; torch {meta['torch']} "
         f"(CUDA build {meta.get('cuda_build') or 'none'})",
         f"- CPU: {meta['cpu']} ({meta['logical_cpus']} logical CPUs); CPU columns use {meta['cpu_threads']} torch threads",
         f"- wall time {meta['wall_s']:.0f} s (budget {meta['budget_s']:.0f} s); stages forked from one process"
         + (" (CLIs run as separate programs)" if meta["exec_clis"] else " (CLIs called through their entry points)"),
         "", "## Goals", "", "| goal | value | result |", "|---|---:|---|"]
    for g in report["goals"]:
        val = _fmt(g["value"], " ms" if g["unit"] == "ms" else "x") + (f" ({g['note']})" if g.get("note") else "")
        L.append(f"| {g['goal']} | {val} | {_verdict(g)} |")
    L += ["", "## Stages", "", f"Imports before the stages: {meta['preload_s']:.0f} s ({meta['preload_cpu_s']:.0f} CPU-s).",
          "", "| stage | status | seconds | CPU s | timeout s | what |", "|---|---|---:|---:|---:|---|"]
    for name, s in st.items():
        err = f" - {s['error']}" if s.get("error") else ""
        L.append(f"| {name} | {s['status']}{err} | {s.get('seconds', 0):.1f} | {_fmt(s.get('cpu_s'))} | "
                 f"{s.get('timeout_s', 0):.0f} | {s.get('what', '')} |")
    env = st.get("env", {}).get("result", {})
    if env:
        L += ["", f"Install: `make install` only (stamp present: {env.get('install_stamp')}); torch "
              f"{env.get('torch')} is the CUDA {env.get('torch_cuda_build')} build constraints.txt pins; packages "
              f"differing from constraints.txt: {env.get('mismatched') or 'none'}."
              + (f" Warnings: {'; '.join(env['warnings'])}." if env.get("warnings") else "")]
    tests = st.get("gpu_tests", {}).get("result", {})
    if tests.get("tests"):
        L += ["", "## GPU tests (pytest)", "", "| test | outcome | seconds |", "|---|---|---:|"]
        L += [f"| `{t['id']}` | {t['outcome']}{(': ' + t['message']) if t['message'] else ''} | {t['seconds']:.1f} |"
              for t in tests["tests"]]
    lat = st.get("latency", {}).get("result", {})
    if lat.get("rows"):
        L += ["", f"## Latency per action chunk ({gpu_label} vs CPU)", "",
              f"`DMPOPolicy.predict_action_chunk`, shapes {lat['shapes']}, the same DMPO network "
              f"({', '.join(str(p) for p in lat['same_network_params'])} parameters) sampled by MeanFlow one-step "
              "and as a DDPM noise predictor (`--policy.generator=diffusion`) with DDIM-10 / DDPM-100; methods "
              "interleaved (examples/benchmarks/latency.py's `run_interleaved`), CUDA synchronised per call.", "",
              "| sampler | NFE | batch | GPU median ms | GPU p90 ms | CPU median ms | GPU speed-up | "
              "GPU time / one-step | CPU time / one-step |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r, c in _gpu_cpu_pairs(lat["rows"], ("nfe", "batch")):
            L.append(f"| {r['sampler']} | {r['nfe']} | {r['batch']} | {_fmt(r['median_ms'])} | {_fmt(r['p90_ms'])} | "
                     f"{_fmt(c['median_ms'])} | {_fmt(r['gpu_speedup'], 'x')} | {_fmt(r['ratio_vs_one_step'], 'x')} | "
                     f"{_fmt(c['ratio_vs_one_step'], 'x')} |")
    bc = st.get("bc_step", {}).get("result", {})
    if bc.get("rows"):
        L += ["", f"## BC training step ({gpu_label} vs CPU)", "",
              "forward + backward + grad-norm clip + optimiser step + EMA, as lerobot-train's update "
              "(examples/benchmarks/latency.py's `train_step`); the DMPOConfig defaults otherwise.", "",
              "| target | batch | GPU ms/step | CPU ms/step | GPU speed-up | GPU samples/s | GPU / flow matching | "
              "CPU / flow matching |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r, c in _gpu_cpu_pairs(bc["rows"], ("method", "batch")):
            L.append(f"| {r['method']} | {r['batch']} | {_fmt(r['median_ms'])} | {_fmt(c['median_ms'])} | "
                     f"{_fmt(r['gpu_speedup'], 'x')} | {_fmt(r['samples_per_s'])} | {_fmt(r['ratio_vs_flow_matching'], 'x')} | "
                     f"{_fmt(c['ratio_vs_flow_matching'], 'x')} |")
    ppo = [(n, st[n]["result"]) for n in ("ppo_cpu", "ppo_gpu_256", "ppo_gpu_1024")
           if st.get(n, {}).get("status") == "ok"]
    if ppo:
        base = st.get("ppo_cpu", {}).get("result", {}).get("collector_env_steps_per_s")
        L += ["", f"## PPO env steps per second (dmpo-finetune on {TASK})", "",
              "Medians over the iterations after the first; PPO = collection + GAE + update, collector = env steps "
              "/ collection time.", "",
              "| run | sim | device | envs | env steps / iteration | iterations | PPO env steps/s | collector env steps/s "
              "| collect s | update s | collector / CPU collector |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for n, r in ppo:
            ratio = r["collector_env_steps_per_s"] / base if base else None
            sim = r["sim_backend"] + (" (dry-run substitute)" if r.get("dry_run_substitute") else "")
            L.append(f"| {n} | {sim} | {r['device']} | {r['num_envs']} | {r['env_steps_per_batch']} | {r['iterations']} | "
                     f"{_fmt(r['ppo_env_steps_per_s'])} | {_fmt(r['collector_env_steps_per_s'])} | {_fmt(r['collect_s'])} | "
                     f"{_fmt(r['update_s'])} | {_fmt(ratio, 'x')} |")
        L.append("")
        L.append(f"Checkpoint: {ppo[0][1]['checkpoint_source']}.")
    tr, ev = st.get("train", {}).get("result", {}), st.get("eval", {}).get("result", {})
    if tr.get("last_step"):
        L += ["", "## lerobot-train and lerobot-eval", "",
              f"- `lerobot-train --policy.type=dmpo --policy.device={tr['device']}`: {tr['steps']} steps, batch "
              f"{tr['batch_size']}, on {st['record']['result'].get('episodes')} recorded {TASK} episodes "
              f"({st['record']['result'].get('frames')} frames); loss {_fmt(tr['first_loss'])} -> "
              f"{_fmt(tr['last_loss'])}; median update {_fmt(tr.get('median_updt_s'))} s/step, data "
              f"{_fmt(tr.get('median_data_s'))} s/step ({_fmt(tr.get('samples_per_s'))} samples/s); "
              f"{tr['seconds_cli']:.0f} s in all"]
    if ev.get("n_episodes"):
        L.append(f"- `lerobot-eval --policy.device={ev['device']}` on {TASK}: {ev['successes']}/{ev['n_episodes']} "
                 f"successes, mean return {_fmt(ev['avg_sum_reward'])}, {ev['seconds_cli']:.0f} s (a 200-step "
                 "checkpoint: the pipeline runs, the success rate is not a result)")
    L += ["", f"Per-stage logs: `logs/<stage>.log`; every number above is in `{Path(meta['report_json']).name}`.", ""]
    path.write_text("\n".join(L))


# -------------------------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None,
                   help="report folder, replaced if it exists [default outputs/gpu_check, --dry-run: outputs/gpu_check_dry]")
    p.add_argument("--dry-run", action="store_true", help="every stage on the CPU at tiny sizes (no goal judged)")
    p.add_argument("--budget-s", type=float, default=BUDGET_S,
                   help=f"the whole run's time limit, seconds [default {BUDGET_S:g}]")
    p.add_argument("--only", default="", help="comma-separated stages to run (default: all)")
    p.add_argument("--exec-clis", action="store_true", help="run the console scripts as separate programs")
    p.add_argument("--no-preload", action="store_true",
                   help="import nothing before forking the stages (each stage then imports what it needs)")
    args = p.parse_args(argv)
    names = [s.name for s in STAGES]
    args.only = [x for x in args.only.split(",") if x]
    if unknown := sorted(set(args.only) - set(names)):
        p.error(f"unknown stage(s) {unknown}; stages: {names}")
    if args.out is None:
        args.out = ROOT / "outputs" / ("gpu_check_dry" if args.dry_run else "gpu_check")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t_start = time.monotonic()
    deadline = t_start + args.budget_s
    out = args.out.resolve()
    os.chdir(ROOT)
    # Libraries that ask torch about CUDA at import time must not initialise it in this process (its
    # children, forked later, could then not use it): NVML answers instead. The children unset this.
    os.environ["PYTORCH_NVML_BASED_CUDA_CHECK"] = "1"
    import torch

    probe = _probe_cuda()
    if not probe.get("available") and not args.dry_run:
        smi = _nvidia_smi()
        gpus = [g.get("name") for g in (smi or {}).get("gpus", [])]
        if gpus:
            print(f"gpu-check: nvidia-smi lists {', '.join(gpus)} but torch {probe.get('torch')} (CUDA "
                  f"{probe.get('cuda_build')}) cannot use it{': ' + probe['error'] if probe.get('error') else ''}; "
                  "nothing run (is the driver new enough for this CUDA build?)")
            return 1
        print(f"gpu-check: no CUDA device here (torch {probe.get('torch')} sees none); nothing run. "
              "`--dry-run` exercises every stage on the CPU.")
        return 0

    from lerobot_dmpo import reporting

    preload = {}
    for name in () if args.no_preload else PRELOAD + (PRELOAD_DRY_ONLY if args.dry_run else ()):
        t0 = time.perf_counter()
        try:
            importlib.import_module(name)
            preload[name] = round(time.perf_counter() - t0, 2)
        except BaseException as e:  # noqa: BLE001  (the stage that needs it fails with the traceback)
            preload[name] = f"{type(e).__name__}: {e}"[:300]
    cuda_in_parent = bool(torch.cuda.is_initialized())
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    preload_cpu_s = own.ru_utime + own.ru_stime
    if cuda_in_parent and not args.dry_run and not args.no_preload:
        # an import initialised CUDA here, and a forked child cannot use it then: start over without preloading
        print("gpu-check: an import initialised CUDA in the parent process; restarting with --no-preload", flush=True)
        os.execv(sys.executable, [sys.executable, str(Path(__file__).resolve()),
                                  *(argv if argv is not None else sys.argv[1:]), "--no-preload"])

    if out.exists():
        shutil.rmtree(out)
    (out / "logs").mkdir(parents=True)
    (out / "stages").mkdir()
    ctx = Ctx(out=out, dry_run=args.dry_run, exec_clis=args.exec_clis,
              sizes=SIZES["dry" if args.dry_run else "gpu"],
              roles={"gpu": "cpu" if args.dry_run else "cuda", "cpu": "cpu"})
    smi = _nvidia_smi()
    meta = {
        "command": shlex.join([os.path.relpath(sys.executable) if not os.path.relpath(sys.executable).startswith("..")
                               else sys.executable, os.path.relpath(__file__), *(argv if argv is not None else sys.argv[1:])]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "host": socket.gethostname(),
        "gpu": probe.get("name"), "driver": ((smi or {}).get("gpus") or [{}])[0].get("driver"),
        "torch": torch.__version__, "cuda_build": torch.version.cuda, "cpu": reporting.cpu_model(),
        "logical_cpus": os.cpu_count(), "cpu_threads": ctx.sizes["cpu_threads"], "budget_s": args.budget_s,
        "exec_clis": args.exec_clis, "no_preload": args.no_preload, "preload_s": round(time.monotonic() - t_start, 1),
        "preload_cpu_s": round(preload_cpu_s, 1), "preload": preload,
        "cuda_initialised_in_parent": cuda_in_parent, "sizes": ctx.sizes, "roles": ctx.roles,
        "report_md": str(out / "gpu_check.md"), "report_json": str(out / "gpu_check.json"),
    }
    print(f"gpu-check{' --dry-run' if args.dry_run else ''}: {probe.get('name') or 'no GPU'}, torch {torch.__version__}; "
          f"imports {meta['preload_s']:.0f} s; report in {out}", flush=True)
    stages: dict[str, dict] = {}
    for stage in STAGES:
        if args.only and stage.name not in args.only:
            continue
        missing = [n for n in stage.needs if stages.get(n, {}).get("status") != "ok"]
        left = deadline - time.monotonic()
        if missing:
            stages[stage.name] = {"status": "skipped", "error": f"needs {', '.join(missing)} (not ok)",
                                  "seconds": 0.0, "timeout_s": 0.0, "what": stage.what, "result": {}}
        elif left < MIN_STAGE_S:
            stages[stage.name] = {"status": "skipped", "error": f"time budget spent ({left:.0f} s left)",
                                  "seconds": 0.0, "timeout_s": 0.0, "what": stage.what, "result": {}}
        else:
            stages[stage.name] = run_stage(ctx, stage, min(stage.timeout_s, left))
        s = stages[stage.name]
        print(f"  {stage.name:<13} {s['status']:<8} {s['seconds']:6.1f} s"
              + (f" (CPU {s['cpu_s']:.1f} s)" if s.get("cpu_s") is not None else "")
              + (f"  {s['error']}" if s.get("error") else ""), flush=True)
    meta["wall_s"] = time.monotonic() - t_start
    report = {"schema": 1, "dry_run": args.dry_run, "meta": meta, "stage_order": list(stages), "stages": stages}
    report["goals"] = goals(report)
    report["summary"] = summary_line(report)
    Path(meta["report_json"]).write_text(json.dumps(_finite(report), indent=1, default=str) + "\n")
    write_markdown(report, Path(meta["report_md"]))
    print(report["summary"], flush=True)
    return 0 if all(s["status"] == "ok" for s in stages.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
