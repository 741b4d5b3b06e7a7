# coocc — every set-up step lives here, so a fresh clone needs only `make demo` / `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
export VIRTUAL_ENV := $(abspath $(VENV))
export PATH := $(abspath $(VENV))/bin:$(PATH)

DEV_STAMP := $(VENV)/.dev-installed
BENCH_STAMP := $(VENV)/.bench-installed

.PHONY: all venv native test test-slow bench bench-loader bench-model bench-step bench-scoring bench-gpu bench-rust profile lint format demo experiments experiments-plan kitti openocc testbed testbed-paper testbed-curves testbed-gate clean

all: native

$(DEV_STAMP): requirements/base.txt requirements/viz.txt requirements/dev.txt requirements/reference.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements/dev.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps -r requirements/reference.txt
	touch $@

$(BENCH_STAMP): $(DEV_STAMP) requirements/bench.txt
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements/bench.txt
	touch $@

venv: $(DEV_STAMP)

# The native module, built in release mode into the venv (editable install of coocc); rebuilt
# only when the Rust sources, the build files or the venv change, so a make target never
# replaces the module under a process that has it loaded (a background experiment) for nothing.
NATIVE_SO := python/coocc/_native.abi3.so
NATIVE_SOURCES := $(shell find rust -name '*.rs' -o -name Cargo.toml) Cargo.toml Cargo.lock pyproject.toml
native: $(NATIVE_SO)
$(NATIVE_SO): $(DEV_STAMP) $(NATIVE_SOURCES)
	$(VENV)/bin/maturin develop --release --quiet

test: native
	cargo test --release -p coocc-kernels
	$(PY) -m pytest -q

test-slow: native
	$(PY) -m pytest -q -m slow

# Every kernel against its peers: the one-process table (agreement checks, every row), then
# the protocol that decides the targets (each side in fresh processes, alternating, the
# lower quartile of the per-pair ratios against the target; PAIRS rounds per case), the
# floors under the rows that miss.
PAIRS ?= 7
bench: native $(BENCH_STAMP)
	$(PY) -m benchmarks.kernels --json bench-results/kernels.json
	$(PY) -m benchmarks.protocol --pairs $(PAIRS) --json bench-results/protocol.json \
	  --md bench-results/protocol.md
	$(PY) -m benchmarks.floors --json bench-results/floors.json --md bench-results/floors.md
	$(PY) -m benchmarks.step --json bench-results/step.json $(if $(BASELINE),--baseline $(BASELINE))

# The training input pipeline at the paper's two resolutions (a nuScenes-sized JPEG set,
# written once to bench-results/loader-data), per stage and with 0/1/2 workers, against
# the authors' mmdet3d steps (docs/results/loader.md).
bench-loader: native
	$(PY) -m benchmarks.loader --json bench-results/loader.json

bench-model: native
	$(PY) -m benchmarks.model --json bench-results/model.json

# The demo's training step: glibc defaults vs coocc's malloc tunables, idle vs one competing
# process (BASELINE=dir adds an earlier build's python/ folder side by side).
bench-step: native
	$(PY) -m benchmarks.step --json bench-results/step.json $(if $(BASELINE),--baseline $(BASELINE))

# The robustness table's conditions scored one pass each vs in the runner's groups (the
# test bed's model on 3 val scenes of data/nusc-sim, written by `make testbed`).
bench-scoring: native
	$(PY) -m benchmarks.scoring --config nusc-sim --data data/nusc-sim --samples 3

# One profiled training step of the demo config and of tiny-synth (docs/results/profile.md).
profile: native
	$(PY) -m benchmarks.profile --config configs/demo.toml --config tiny-synth \
	  --md bench-results/profile.md

# On a CUDA machine: the gpu-marked parity tests, then inference latency and peak memory.
bench-gpu: native
	$(PY) -m pytest -q -m gpu
	$(PY) -m benchmarks.gpu --json bench-results/gpu.json
	$(PY) -m benchmarks.sparse_twin --device cuda --json bench-results/sparse_twin_cuda.json
	$(PY) -m benchmarks.loader --image-decode device --device cuda --workers 0 1 2 \
	  --json bench-results/loader_cuda.json --md bench-results/loader_cuda.md

bench-rust:
	cargo bench -p coocc-kernels

lint: $(DEV_STAMP)
	cargo fmt --all -- --check
	cargo clippy --workspace --release -- -D warnings
	$(VENV)/bin/ruff check python tests benchmarks
	$(VENV)/bin/ruff format --check python tests benchmarks
	$(VENV)/bin/mypy
	$(PY) -m mypy.stubtest coocc._native

format: $(DEV_STAMP)
	cargo fmt --all
	$(VENV)/bin/ruff format python tests benchmarks
	$(VENV)/bin/ruff check --fix python tests benchmarks

# The main job: synthetic nuScenes-layout data (cached in data/demo), train the tiny fused
# model, evaluate it on held-out scenes next to the trivial baseline, write pictures.
DEMO_DATA ?= data/demo
DEMO_RUN ?= runs/demo
demo: native
	@start=$$(date +%s); set -e; \
	if [ ! -f $(DEMO_DATA)/index_val.json ]; then \
	  coocc synth --out $(DEMO_DATA) --samples 40 --seed 1000 --split train; \
	  coocc synth --out $(DEMO_DATA) --samples 8 --seed 5000 --split val; \
	fi; \
	rm -rf $(DEMO_RUN); \
	coocc train --config configs/demo.toml --data $(DEMO_DATA) --out $(DEMO_RUN) --val-split ''; \
	coocc eval --ckpt $(DEMO_RUN)/last.pt --data $(DEMO_DATA) --split val \
	  --baseline-split train --ablate images --ablate lidar --json $(DEMO_RUN)/eval.json; \
	coocc viz prediction --ckpt $(DEMO_RUN)/last.pt --data $(DEMO_DATA) --split val \
	  --out $(DEMO_RUN)/viz --count 3; \
	echo "demo finished in $$(( $$(date +%s) - start )) s; results in $(DEMO_RUN)/eval.json"

# The experiment suite (README "Experiments", docs/results/experiments.md): the paper's tables
# on the nusc-sim test bed with separate splits — 80 training scenes, 16 val scenes (every
# recipe choice: the nusc-sim preset and its budget were tuned there) and 100 test scenes,
# the only ones the tables report — the test bed's model (--config nusc-sim), three seeds
# per row and, for each table's headline comparisons, seeds until their paired MDE is at
# most EXP_MDE mIoU (at most EXP_MAX_SEEDS). Runs are kept in runs/experiments, so an
# interrupted suite resumes; the committed tables' runs are reused (--reuse) where the
# store lacks them, so a fresh clone extends them instead of training them again.
# TABLES=... runs a subset; EXP_SETS adds overrides. The tables of the first suite (the
# demo's scenes, tuned on their val split) are in docs/results/experiments-v1/.
EXP_DATA ?= data/nusc-sim-tables
EXP_SETS ?=
EXP_OUT ?= docs/results/experiments
EXP_RUNS ?= runs/experiments
EXP_SEEDS ?= 3
EXP_MDE ?= 1.0
EXP_MAX_SEEDS ?= 12
TABLES ?= modalities components fusion robustness ranges miscalib-training efficiency
$(EXP_DATA)/index_test.json: | native
	coocc synth --preset nusc-sim --out $(EXP_DATA) --samples 80 --seed 1000 --split train
	coocc synth --preset nusc-sim --out $(EXP_DATA) --samples 16 --seed 5000 --split val
	coocc synth --preset nusc-sim --out $(EXP_DATA) --samples 100 --seed 9000 --split test

$(EXP_DATA)-miscalib/index_train.json: | native
	coocc synth --preset nusc-sim --out $(EXP_DATA)-miscalib --samples 80 --seed 1000 \
	  --split train --miscalib-rot 1 --miscalib-trans 5

EXP_ARGS = --config nusc-sim --data $(EXP_DATA) --val-split test \
  --data-miscalib $(EXP_DATA)-miscalib --runs $(EXP_RUNS) --seeds $(EXP_SEEDS) $(EXP_SETS)
EXP_MDE_ARGS = --target-mde $(EXP_MDE) --max-seeds $(EXP_MAX_SEEDS)
experiments: native $(EXP_DATA)/index_test.json $(EXP_DATA)-miscalib/index_train.json
	@set -e; \
	reuse=""; \
	for f in $(EXP_OUT)/*/results.json; do \
	  case $$f in */efficiency/*) ;; *) if [ -f $$f ]; then reuse="$$reuse --reuse $$f"; fi;; esac; \
	done; \
	for table in $(TABLES); do \
	  coocc experiment $$table $(EXP_ARGS) --out $(EXP_OUT)/$$table \
	    $$([ $$table = efficiency ] || echo $(EXP_MDE_ARGS) $$reuse); \
	done

# What `make experiments` would do now, table by table (a run shared by several tables is
# listed under each and trained once), with the training time left at the store's rates.
experiments-plan: native
	@for table in $(filter-out efficiency,$(TABLES)); do \
	  coocc experiment $$table $(EXP_ARGS) --out $(EXP_OUT)/$$table $(EXP_MDE_ARGS) --plan; \
	done

# SemanticKITTI (Table III) on the synthetic KITTI layout: 40 training frames (sequence 00),
# 8 held-out (sequence 08), the demo's model on the benchmark's grid
# (configs/kitti-demo.toml), three seeds; the table per class in the benchmark's order and
# the fused model's submission.zip.
KITTI_DATA ?= data/kitti
KITTI_OUT ?= docs/results/benchmarks/kitti
kitti: native
	@set -e; \
	if [ ! -d $(KITTI_DATA)/sequences/08 ]; then \
	  coocc synth --preset kitti --out $(KITTI_DATA) --samples 40 --seed 1000 --split train; \
	  coocc synth --preset kitti --out $(KITTI_DATA) --samples 8 --seed 5000 --split val; \
	fi; \
	reuse=""; if [ -f $(KITTI_OUT)/results.json ]; then reuse="--reuse $(KITTI_OUT)/results.json"; fi; \
	coocc experiment kitti --config configs/kitti-demo.toml --data $(KITTI_DATA) \
	  --runs runs/kitti --out $(KITTI_OUT) --seeds 3 $$reuse

# nuScenes-Occupancy (the appendix's table) on the synthetic nuScenes-Occupancy layout
# (openocc-tiny: 0.2 m GT over ±51.2 m): 40 training samples, 8 held out, the demo's model
# fused at 0.8 m (configs/openocc-demo.toml), three seeds; M-CONet against Co-Occ.
OPENOCC_DATA ?= data/openocc
OPENOCC_OUT ?= docs/results/benchmarks/openocc
openocc: native
	@set -e; \
	if [ ! -f $(OPENOCC_DATA)/index_val.json ]; then \
	  coocc synth --preset openocc-tiny --out $(OPENOCC_DATA) --samples 40 --seed 1000 \
	    --split train --ignore-interior; \
	  coocc synth --preset openocc-tiny --out $(OPENOCC_DATA) --samples 8 --seed 5000 \
	    --split val --ignore-interior; \
	fi; \
	reuse=""; if [ -f $(OPENOCC_OUT)/results.json ]; then reuse="--reuse $(OPENOCC_OUT)/results.json"; fi; \
	coocc experiment openocc --config configs/openocc-demo.toml --data $(OPENOCC_DATA) \
	  --runs runs/openocc --out $(OPENOCC_OUT) --seeds 3 $$reuse

# The nusc-sim test bed (docs/results/testbed.md): its set (40 train, 16 val scenes), the
# audit of the train split, and the positive controls on it: the oracle camera against
# LiDAR-only (controls) and the RGB modalities, three seeds each, the test bed's model
# (--config nusc-sim). Runs are kept in runs/testbed, so an interrupted run resumes; the
# committed tables' runs are reused (--reuse) where the store lacks them.
SIM_DATA ?= data/nusc-sim
SIM_OUT ?= docs/results/testbed
SIM_TABLES ?= controls modalities
$(SIM_DATA)/index_val.json: | native
	coocc synth --preset nusc-sim --out $(SIM_DATA) --samples 40 --seed 1000 --split train
	coocc synth --preset nusc-sim --out $(SIM_DATA) --samples 16 --seed 5000 --split val

testbed: native $(SIM_DATA)/index_val.json
	@set -e; \
	coocc synth audit --data $(SIM_DATA) --json $(SIM_OUT)/audit.json; \
	reuse=""; \
	for f in $(SIM_OUT)/*/results.json; do if [ -f $$f ]; then reuse="$$reuse --reuse $$f"; fi; done; \
	for table in $(SIM_TABLES); do \
	  coocc experiment $$table --config nusc-sim --data $(SIM_DATA) --runs runs/testbed \
	    --out $(SIM_OUT)/$$table --seeds 3 $$reuse; \
	done

# The components table (Table III's ablation) on the test bed with the paper's architecture
# at the test bed's size (preset nusc-sim-paper: BEVDepth DepthNet, sparse LiDAR encoder,
# two-way shared-gate GSFusion, OpenOccupancy decoder and head), three seeds: whether the
# light decoder's conclusions hold on the authors' model.
testbed-paper: native $(SIM_DATA)/index_val.json
	@set -e; \
	reuse=""; f=$(SIM_OUT)/components-paper/results.json; [ -f $$f ] && reuse="--reuse $$f"; \
	coocc experiment components --config nusc-sim-paper --data $(SIM_DATA) --runs runs/testbed \
	  --out $(SIM_OUT)/components-paper --seeds 3 $$reuse

# Learning curves on the tables' training set (the suite's 80 scenes), scored on its val
# split after every epoch: every modalities row, two seeds, twice the tables' budget (12
# epochs, the learning-rate step at 10), from which the tables' budget is chosen.
CURVE_SETS = --seeds 2 --set optim.epochs=12 --set 'optim.milestones=[10]'
testbed-curves: native $(EXP_DATA)/index_test.json
	coocc experiment curves --config nusc-sim --data $(EXP_DATA) --runs $(EXP_RUNS) \
	  --out $(EXP_OUT)/curves $(CURVE_SETS)

# The light decoder's refinement gate, chosen on the same val split: the curves' models
# (the same runs; trained by testbed-curves) scored at their own gate and at 0.4-0.1.
testbed-gate: native $(EXP_DATA)/index_test.json
	coocc experiment gate --config nusc-sim --data $(EXP_DATA) --runs $(EXP_RUNS) \
	  --out $(EXP_OUT)/gate $(CURVE_SETS)

clean:
	rm -rf target $(VENV) bench-results runs
