"""Data-parallel (DDP) behaviour cloning: ``torchrun --nproc-per-node=2 lerobot-train --policy.type=dmpo`` on CPU.

Two CPU processes (gloo) with a per-process batch of ``B`` train on the same global batches as one
process with ``2 B``: LeRobot's sampler gives every rank the same permutation and accelerate deals
rank r the r-th ``B`` samples of each global batch; the policy draws the MeanFlow noise and times of
the global batch on every rank and keeps its own rows (``DMPOModel._data_parallel_draws``), so the two
runs differ only by

* the dispersive term, a statistic of each rank's batch (mean of the ranks' terms, not the term of
  the global batch): ``loss`` differs by ``dispersive_weight * (dispersive gap)``;
* floating-point rounding (per-rank matmuls of ``B`` rows, the gloo all-reduce).

Everything is seeded and single-threaded, so both runs are deterministic and the tolerances below are
measured values with a margin (not statistical bounds). Measured on this repository (seeds 0, 1, 2;
10 steps, B = 16, the ``reach_dataset`` fixture):

=========================================  ==========================  ==========  ==========================
quantity (per logged step, log_freq=1)     measured |2-proc - 1-proc|  tolerance   the same runs when broken
=========================================  ==========================  ==========  ==========================
``meanflow_loss`` (the generator part)     0.000 (3 logged decimals)   0.005 abs   0.031 at step 1 with local
                                                                                   draws (the same on all ranks)
``grdn`` (global grad norm, before clip)   <= 6e-4 relative            1e-2 rel    up to 51 % (local draws);
                                                                                   2x if gradients were summed
``loss``                                   <= 1.5 % relative           5e-2 rel    2x if the ranks' losses
                                                                                   were summed
weights after 10 steps |dW2 - dW1|/|dW1|   2.4e-3 - 3.0e-3             3e-2        0.505 (local draws)
                                           (2e-6 with dispersive off)
=========================================  ==========================  ==========  ==========================

The 2-process run goes through a copy of the ``lerobot-train`` console script with a read-only hook
that saves every rank's in-memory state dict before the first update and at checkpoint time, to check
that DDP kept the ranks bit-identical (the MeanFlow JVP runs inside DDP's forward), that rank 0 wrote
exactly those weights (EMA included) once, and that the checkpoint loads.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import TEST_ENV, VENV_BIN

from lerobot_dmpo.modeling_dmpo import DMPOPolicy
from lerobot_dmpo.reporting import parse_train_log

pytestmark = pytest.mark.integration

STEPS = 10
B = 16  # per process; the 1-process run uses 2 * B
SEED = 0
# The dispersive term is on (it is off by default): the per-rank statistic it is, is what this test pins.
DISPERSIVE_WEIGHT = 0.5  # DMPOConfig's default weight, with the infonce_l2 term on the observation embedding

MEANFLOW_ABS_TOL = 5e-3
GRAD_NORM_REL_TOL = 1e-2
LOSS_REL_TOL = 5e-2
WEIGHT_DELTA_REL_TOL = 3e-2

# `lerobot-train`'s console script (lerobot.scripts.lerobot_train:main) plus a hook that only reads.
TRAIN_WITH_DUMPS = '''
import os, sys
from pathlib import Path
import torch
import lerobot.scripts.lerobot_train as lt

DUMP = Path(os.environ["DMPO_DUMP_DIR"])
_update, _save, _first = lt.update_policy, lt.save_checkpoint, [True]


def _dump(name, policy, accelerator):
    DUMP.mkdir(parents=True, exist_ok=True)
    sd = accelerator.unwrap_model(policy).state_dict()
    torch.save({k: v.detach().clone() for k, v in sd.items()}, DUMP / f"rank{accelerator.process_index}_{name}.pt")


def update_policy(train_metrics, policy, batch, *args, accelerator, **kwargs):
    if _first[0]:
        _first[0] = False
        _dump("init", policy, accelerator)
    return _update(train_metrics, policy, batch, *args, accelerator=accelerator, **kwargs)


def save_checkpoint(*, policy, accelerator, **kwargs):
    _dump("final", policy, accelerator)
    return _save(policy=policy, accelerator=accelerator, **kwargs)


lt.update_policy, lt.save_checkpoint = update_policy, save_checkpoint
sys.argv[0] = "lerobot-train"
sys.exit(lt.main())
'''


def _train_args(dataset_root: Path, out: Path, batch_size: int) -> list[str]:
    return [
        "--policy.type=dmpo", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.dispersive_variant=infonce_l2", f"--policy.dispersive_weight={DISPERSIVE_WEIGHT}",
        "--dataset.repo_id=local/reach", f"--dataset.root={dataset_root}", f"--output_dir={out}",
        f"--steps={STEPS}", f"--batch_size={batch_size}", f"--save_freq={STEPS}", "--log_freq=1",
        "--num_workers=0", "--env_eval_freq=0", "--trackio.enable=false", f"--seed={SEED}",
    ]


@pytest.fixture(scope="module")
def runs(reach_dataset, tmp_path_factory):
    """The 1-process run (plain ``lerobot-train``, batch 2B) and the 2-process run (torchrun, batch B
    per process), started together: each process has one thread, and they do not interact."""
    root = tmp_path_factory.mktemp("ddp")
    script = root / "train_with_dumps.py"
    script.write_text(TRAIN_WITH_DUMPS)
    one, two, dumps = root / "one_proc", root / "two_proc", root / "dumps"
    cmds = {
        "1": ([str(VENV_BIN / "lerobot-train"), *_train_args(reach_dataset, one, 2 * B)], {}),
        # --standalone: torchrun picks a free rendezvous port (no clash with parallel test workers)
        "2": ([str(VENV_BIN / "torchrun"), "--standalone", "--nproc-per-node=2", str(script),
               *_train_args(reach_dataset, two, B)], {"DMPO_DUMP_DIR": str(dumps)}),
    }
    t0 = time.perf_counter()
    procs = {k: subprocess.Popen(cmd, env={**TEST_ENV, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True) for k, (cmd, env) in cmds.items()}
    logs = {}
    for k, proc in procs.items():
        try:
            logs[k], _ = proc.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            for p in procs.values():
                p.kill()
            raise
    for k, proc in procs.items():
        assert proc.returncode == 0, f"{' '.join(cmds[k][0])} failed ({proc.returncode}):\n{logs[k][-6000:]}"
    print(f"1-proc and 2-proc runs: {time.perf_counter() - t0:.0f} s")
    return {"one": one, "two": two, "dumps": dumps, "log1": logs["1"], "log2": logs["2"]}


def _rows(log: str) -> list[dict[str, float]]:
    rows = parse_train_log(log)
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1)), log[-3000:]
    return rows


def _ckpt(out: Path) -> Path:
    return out / "checkpoints" / "last" / "pretrained_model"


def _trained(sd: dict[str, torch.Tensor]) -> torch.Tensor:
    """The trained network's weights (``model.*``; not the EMA copy), flattened."""
    return torch.cat([v.flatten() for k, v in sd.items() if k.startswith("model.") and v.is_floating_point()])


def test_two_processes_form_one_data_parallel_group(runs):
    for key, world in (("log1", 1), ("log2", 2)):
        log = runs[key]
        assert f"Effective batch size: {2 * B if world == 1 else B} x {world} dp workers x 1 grad accum = {2 * B}" in log
    assert "topology: dp_replicate=2, dp_shard=1" in runs["log2"]


def test_loss_and_gradients_match_one_process_on_the_global_batch(runs):
    r1, r2 = _rows(runs["log1"]), _rows(runs["log2"])
    for a, b in zip(r1, r2, strict=True):
        step = int(a["step"])
        # the generator loss: same samples, same noise and times, same weights (up to rounding)
        assert abs(b["meanflow_loss"] - a["meanflow_loss"]) <= MEANFLOW_ABS_TOL, (step, a, b)
        # the gradient averaged over the ranks is the gradient of the global batch
        assert abs(b["grdn"] - a["grdn"]) <= GRAD_NORM_REL_TOL * a["grdn"], (step, a, b)
        # the logged loss is the ranks' mean; it differs by the dispersive term of the local batches
        assert abs(b["loss"] - a["loss"]) <= LOSS_REL_TOL * abs(a["loss"]), (step, a, b)
        for row in (a, b):
            assert row["loss"] == pytest.approx(row["meanflow_loss"] + DISPERSIVE_WEIGHT * row["dispersive_loss"],
                                                abs=3e-3), (step, row)


def test_weights_after_training_match_one_process(runs):
    init = torch.load(runs["dumps"] / "rank0_init.pt")
    two = torch.load(runs["dumps"] / "rank0_final.pt")
    one = DMPOPolicy.from_pretrained(_ckpt(runs["one"])).state_dict()
    d1, d2 = _trained(one) - _trained(init), _trained(two) - _trained(init)
    assert d1.norm() > 0
    rel = float((d2 - d1).norm() / d1.norm())
    print(f"|dW(2 proc) - dW(1 proc)| / |dW(1 proc)| = {rel:.2e}")
    assert rel <= WEIGHT_DELTA_REL_TOL, rel


def test_ranks_stay_identical_and_rank0_writes_one_loadable_checkpoint(runs):
    dumps = runs["dumps"]
    assert sorted(p.name for p in dumps.iterdir()) == [
        "rank0_final.pt", "rank0_init.pt", "rank1_final.pt", "rank1_init.pt"]
    for name in ("init", "final"):
        s0, s1 = torch.load(dumps / f"rank0_{name}.pt"), torch.load(dumps / f"rank1_{name}.pt")
        assert s0.keys() == s1.keys()
        for k in s0:
            assert torch.equal(s0[k], s1[k]), (name, k)  # DDP kept the replicas bit-identical
    final = torch.load(dumps / "rank0_final.pt")
    assert int(final["ema_updates"]) == STEPS  # policy.update() (the EMA) ran once per optimiser step

    out = runs["two"]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [f"{STEPS:06d}", "last"]
    assert runs["log2"].count("Model weights successfully saved") == 1
    ckpt = _ckpt(out)
    assert {"config.json", "model.safetensors", "train_config.json"} <= {p.name for p in ckpt.iterdir()}
    assert not list(ckpt.glob("model-*-of-*.safetensors"))
    policy = DMPOPolicy.from_pretrained(ckpt)
    saved = policy.state_dict()
    assert saved.keys() == final.keys()
    for k in final:
        assert torch.equal(saved[k], final[k]), k  # rank 0 wrote the weights both ranks hold, EMA included
    ema = torch.cat([v.flatten() for k, v in saved.items() if k.startswith("ema_model.") and v.is_floating_point()])
    assert not torch.equal(ema, _trained(saved))  # the EMA copy is an average, not the trained weights
    obs = {"observation.state": torch.zeros(2, 6)}
    noise = torch.randn(2, policy.config.horizon, 2, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(policy.eval().predict_action_chunk(obs, noise=noise)).all()


@pytest.mark.parametrize("generator", ["meanflow", "flow_matching", "diffusion"])
def test_each_rank_draws_its_rows_of_the_global_batch_draws(generator, monkeypatch):
    """The mechanism, without processes: outside a process group the loss functions draw for
    themselves (``{}``); on rank r of W, the noise and times are rows ``[r B, (r + 1) B)`` of the draws
    one process makes for ``W B`` samples (so ranks differ, and match the 1-process run)."""
    import torch.distributed as dist
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_dmpo.configuration_dmpo import DMPOConfig
    from lerobot_dmpo.generative.meanflow import sample_times

    cfg = DMPOConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (6,))},
                     output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
                     hidden_dim=32, generator=generator, device="cpu")
    model = DMPOPolicy(cfg).model
    actions = torch.zeros(B, cfg.horizon, 2)
    assert not dist.is_initialized()
    assert model._data_parallel_draws(actions) == {}

    world = 3
    torch.manual_seed(5)
    noise = torch.randn(world * B, cfg.horizon, 2)
    if generator == "diffusion":
        times = {"timesteps": torch.randint(0, cfg.diffusion_train_steps, (world * B,))}
    else:
        t, r = sample_times(world * B, model.loss_cfg)
        times = {"t": t} if generator == "flow_matching" else {"t": t, "r": r}
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_world_size", lambda group=None: world)
    for rank in range(world):
        monkeypatch.setattr(dist, "get_rank", lambda group=None, rank=rank: rank)
        torch.manual_seed(5)
        draws = model._data_parallel_draws(actions)
        rows = slice(rank * B, (rank + 1) * B)
        assert draws.keys() == {"noise", *times}
        assert torch.equal(draws["noise"], noise[rows])
        for k, v in times.items():
            assert torch.equal(draws[k], v[rows]), k


def test_random_shift_offsets_are_the_ranks_rows_of_the_global_batch(monkeypatch):
    """Image augmentation under data parallelism: rank r's crops are rows ``[r n, (r + 1) n)`` of the
    crops one process makes of the whole global batch (not a repeat of rank 0's offsets)."""
    import torch.distributed as dist

    from lerobot_dmpo.nn.encoders import random_shift

    world, n, pad = 3, 4, 4
    images = torch.rand(world * n, 3, 12, 12, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(7)
    one_process = random_shift(images, pad)
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_world_size", lambda group=None: world)
    per_rank = []
    for rank in range(world):
        monkeypatch.setattr(dist, "get_rank", lambda group=None, rank=rank: rank)
        torch.manual_seed(7)  # every rank seeded alike, as lerobot-train does
        per_rank.append(random_shift(images[rank * n:(rank + 1) * n], pad))
    assert torch.equal(torch.cat(per_rank), one_process)
    assert not torch.equal(per_rank[0], random_shift(images[:n], 0))  # it did shift
