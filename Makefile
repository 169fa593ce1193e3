# One entry point for the work people repeat. `make help` lists the targets.
# Everything runs in a project virtualenv (.venv) so a fresh machine needs only python3, pip and cargo.
PY      ?= python3
VENV    ?= .venv
BIN      = $(VENV)/bin
OUT     ?= cdmpm-demo

.PHONY: help venv demo install test test-rust test-python lint bench bench-rust bench-year slow

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/'

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

install: $(BIN)/python  ## build the Rust core (release) and install cdmpm with its test extras into .venv
	$(BIN)/pip install --quiet '.[test]'

demo: $(BIN)/python  ## install cdmpm and run the paper's Example 2 end to end (figures and tables in $(OUT)/)
	$(BIN)/pip install --quiet .
	$(BIN)/cdmpm demo --out $(OUT)

test-rust:  ## Rust unit and property tests of the core (no Python needed)
	cargo test --workspace --release

test-python: install  ## the Python test suite (slow studies excluded)
	$(BIN)/python -m pytest -q

test: test-rust test-python  ## everything: Rust and Python tests

slow: install  ## the long studies (marked slow)
	$(BIN)/python -m pytest -q -m slow

lint: install  ## clippy, rustfmt, ruff, mypy and the stub check of the Rust extension must be clean
	cargo clippy --all-targets -- -D warnings
	cargo fmt --check
	$(BIN)/pip install --quiet ruff mypy
	$(BIN)/ruff check python tests benches
	$(BIN)/mypy python/cdmpm
	$(BIN)/python -m mypy.stubtest cdmpm._core

bench: install  ## Python benchmarks: Rust core against the NumPy baseline, in one run
	$(BIN)/python benches/bench_identify.py

bench-year: install  ## scoring a synthetic loop-month on 1 and 2 local Dask workers (benches/loop_year.py; drop --quick for a year)
	$(BIN)/python benches/loop_year.py --quick

bench-rust:  ## criterion benches of the Rust kernels
	cargo bench -p cdmpm-core
