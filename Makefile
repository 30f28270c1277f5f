# Two entry points (see README): `make demo` runs the end-to-end DMPO job, `make test` the test suite.
# Both create .venv with Python 3.12 on first use, install system packages when root on Debian, and
# install this package (editable) with the exact versions in constraints.txt (with uv, pinned there too:
# the same packages as pip, in a third of the time). Re-runs are fast.

SHELL := /bin/bash
VENV ?= .venv
PYTHON ?= $(shell scripts/find_python.sh)
STAMP := $(VENV)/.dmpo-installed
export HF_HUB_OFFLINE ?= 1
export WANDB_MODE ?= disabled
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: install system-deps test test-all lint demo bench bench-bc-step bench-tasks bench-vit-stem bench-finetune bench-one-step bench-bc bench-compare bench-dispersive bench-diffusion bench-faults bench-long bench-scale bench-qlearn gpu-check clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/install_system_deps.sh
	@scripts/install_system_deps.sh
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -c constraints.txt uv
	$(VENV)/bin/uv pip install --python $(VENV)/bin/python -q -c constraints.txt -e '.[dev]'
	@touch $@

system-deps:
	@scripts/install_system_deps.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check lerobot_dmpo torchrl_ext tests examples lerobot_policy_dmpo.py

## The test command: unit + integration tests (real lerobot-train / lerobot-eval / simulators), no slow ones.
test: $(STAMP) lint
	$(VENV)/bin/python -m pytest -m "not slow" -q -p no:cacheprovider -n 2 --dist loadfile --no-loadscope-reorder --durations=25 tests

test-all: $(STAMP)
	$(VENV)/bin/python -m pytest -q -p no:cacheprovider -n 2 --dist loadfile --no-loadscope-reorder tests

## The main job: demos -> lerobot-train (BC) -> TorchRL PPO fine-tuning -> lerobot-eval -> report.
DEMO_ARGS ?=
demo: $(STAMP)
	$(VENV)/bin/python examples/demo.py $(DEMO_ARGS)

bench: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/latency.py --out outputs/benchmarks/latency
	$(VENV)/bin/python examples/benchmarks/bc_step_cost.py --out outputs/benchmarks/bc_step_cost

## The BC step of each generator (MeanFlow JVP / finite difference, flow matching, diffusion, LeRobot diffusion),
## batch 64 and 256, interleaved in one process with 1 torch thread.
bench-bc-step: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/bc_step_cost.py --out outputs/benchmarks/bc_step_cost

bench-vit-stem: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/vit_stem_cost.py --out outputs/benchmarks/vit_stem_cost

bench-tasks: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/tasks.py

bench-finetune: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/finetune_evidence.py

## One step vs four: the controlled problem (minutes), then lerobot-train/lerobot-eval on both tasks (hours).
bench-one-step: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/one_step_gap.py --steps 1500

## Faults survived and bad input refused: kill -9 + resume of both trainers, damaged files (minutes).
bench-faults: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/faults.py --out outputs/benchmarks/faults --overwrite

## 10,000 BC steps and 200 PPO iterations at the defaults: no NaN/inf, gradient norms, BC learning curve (about an hour).
bench-long: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/long_run.py --out outputs/benchmarks/long_run

## BC samples/s with 1 and 2 torchrun processes, PPO env steps/s with 1 and 2 collector workers (minutes).
bench-scale: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/scale.py --out outputs/benchmarks/scale

## Mixed-quality data: DMPO BC vs MeanFlow Q-learning (offline, + online) vs TorchRL's FQLLoss, best-of-K 1/5/10 (about an hour).
QLEARN_ARGS ?=
bench-qlearn: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/qlearning.py --out outputs/benchmarks/qlearning $(QLEARN_ARGS)

## DMPO beside flow matching, diffusion (DDIM/DDPM), D2PPO, DPPO, FPO and Gaussian PPO (about 3 hours on this CPU; the
## README ran the two fine-tuning seeds as two processes in parallel).
COMPARE_ARGS ?= --ft-seeds 0,1 --ft-env-steps 60000 --ft-eval-every 6
bench-compare: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/compare.py --task FetchPickAndPlace-v4 $(COMPARE_ARGS)
	$(VENV)/bin/python examples/benchmarks/compare.py --task PickCube-v1 --ft-env-steps 0

BC_VARIANTS ?= logit_normal,mix_0.5,uniform
bench-bc: $(STAMP)
	$(VENV)/bin/python examples/benchmarks/bc_study.py --task PickCube-v1 --variants $(BC_VARIANTS) --train-seeds 0,1,2
	$(VENV)/bin/python examples/benchmarks/bc_study.py --task FetchPickAndPlace-v4 --variants $(BC_VARIANTS) --train-seeds 0,1

## The dispersive study: PickCube-v1 from its camera (64x64 + state), 20 and 100 demos, 3 training seeds,
## the dispersive loss off, on each layer and with each loss, the ViT's strided stem, 2,000 steps (about 17
## CPU-minutes of training and 7 of evaluation per run here: 48 runs, about 10 hours two at a time), each
## variant against the defaults seed for seed.
DISPERSIVE_VARIANTS ?= strided_no_dispersive,strided_dispersive,strided_disp_early,strided_disp_mid,strided_disp_late,strided_disp_cosine,strided_disp_hinge,strided_disp_covariance
DISPERSIVE_ARGS ?= --steps 2000 --train-seeds 0,1,2 --eval-episodes 50 --reference strided_no_dispersive
bench-dispersive: $(STAMP)
	for n in 20 100; do \
	  $(VENV)/bin/python examples/benchmarks/bc_study.py --task PickCube-v1 --obs-type pixels_agent_pos --demos $$n \
	    --variants $(DISPERSIVE_VARIANTS) $(DISPERSIVE_ARGS) || exit 1; \
	done

## LeRobot's diffusion beside DMPO, its Adam lr tuned: one 9,000-step run per lr on FetchPickAndPlace-v4, two
## at a time (about 1.5 hours per pair here, evaluation included), then the sweep's table and plots.
DIFFUSION_TASK ?= FetchPickAndPlace-v4
DIFFUSION_LRS ?= 0.0001 0.0003 0.001
DIFFUSION_ARGS ?= --steps 9000 --save-every 3000
bench-diffusion: $(STAMP)
	set -e; lrs=($(DIFFUSION_LRS)); for ((i = 0; i < $${#lrs[@]}; i += 2)); do \
	  for lr in "$${lrs[@]:i:2}"; do \
	    $(VENV)/bin/python examples/benchmarks/diffusion_baseline.py --task $(DIFFUSION_TASK) --lr $$lr \
	      $(DIFFUSION_ARGS) --out outputs/benchmarks/diffusion_lr$$lr & \
	  done; \
	  for job in $$(jobs -p); do wait $$job; done; \
	done; \
	$(VENV)/bin/python examples/benchmarks/diffusion_baseline.py --task $(DIFFUSION_TASK) --out \
	  outputs/benchmarks/diffusion_lr_sweep --lr-sweep $(foreach lr,$(DIFFUSION_LRS),outputs/benchmarks/diffusion_lr$(lr))

## The GPU path on a CUDA machine, one run under 8 minutes: the GPU tests, GPU-vs-CPU timings (latency, BC
## step, PPO env steps/s with ManiSkill GPU simulation), lerobot-train/-eval on cuda; one report (docs/gpu.md).
## Without CUDA it says so and exits 0; GPU_CHECK_ARGS=--dry-run runs every stage on the CPU at tiny sizes.
GPU_CHECK_ARGS ?=
gpu-check: $(STAMP)
	$(VENV)/bin/python scripts/gpu_check.py $(GPU_CHECK_ARGS)

clean:
	rm -rf $(VENV) outputs
