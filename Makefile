# coocc — every set-up step lives here, so a fresh clone needs only `make demo` / `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
export VIRTUAL_ENV := $(abspath $(VENV))
export PATH := $(abspath $(VENV))/bin:$(PATH)

DEV_STAMP := $(VENV)/.dev-installed
BENCH_STAMP := $(VENV)/.bench-installed

.PHONY: all venv native test test-slow bench bench-model bench-rust lint format demo clean

all: native

$(DEV_STAMP): requirements/base.txt requirements/dev.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements/dev.txt
	touch $@

$(BENCH_STAMP): $(DEV_STAMP) requirements/bench.txt
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements/bench.txt
	touch $@

venv: $(DEV_STAMP)

# The native module, built in release mode into the venv (editable install of coocc).
native: $(DEV_STAMP)
	$(VENV)/bin/maturin develop --release --quiet

test: native
	cargo test --release -p coocc-kernels
	$(PY) -m pytest -q

test-slow: native
	$(PY) -m pytest -q -m slow

bench: native $(BENCH_STAMP)
	$(PY) -m benchmarks.kernels --json bench-results/kernels.json

bench-model: native
	$(PY) -m benchmarks.model --json bench-results/model.json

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

# The main job. Until training lands it runs the kernel benchmark against the peers.
demo: bench

clean:
	rm -rf target $(VENV) bench-results
