# The two commands of the README are `make demo` and `make test`; both create the Python
# environment first, so they work on a fresh clone.
SHELL := /bin/bash
VENV ?= .venv
PYTHON ?= python3
PIP := $(VENV)/bin/pip
# One target dir for everything (cold builds of zenoh, polars and tract are slow).
export CARGO_TARGET_DIR ?= $(CURDIR)/target
# The training package the cloud embeds lives in this venv.
export EXO_VENV := $(CURDIR)/$(VENV)
# Clippy lints every workspace crate while it is compiled for the tests (clippy-driver as the
# workspace wrapper, `-D warnings`), so the dependencies are compiled once, not a second time
# in check mode as `cargo clippy` would. Every cargo call below shares these settings, so the
# workspace crates are not rebuilt between targets.
export RUSTC_WORKSPACE_WRAPPER := $(shell rustc --print sysroot)/bin/clippy-driver
export CLIPPY_ARGS := -D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__

.PHONY: venv edge-bin test test-rust test-python lint demo clean fuzz

venv: $(VENV)/.installed

$(VENV)/.installed: training/pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet -e 'training[test]'
	@touch $@

lint:
	cargo fmt --all --check

test-rust:
	cargo test --workspace --all-targets --locked

# The binaries come from the same build as the tests (same feature unification, so nothing
# is compiled twice).
edge-bin:
	cargo test --workspace --all-targets --locked --no-run

test-python: venv edge-bin
	EXO_EDGE=$(CARGO_TARGET_DIR)/debug/exo-edge EXO_DATA=$(CARGO_TARGET_DIR)/debug/exo-data $(VENV)/bin/python -m pytest -q training/tests deploy/fleet/tests

# The Python environment is installed while the Rust tests compile (neither needs the other);
# the tests themselves then run one suite at a time (the real-time tests want the cores).
test: lint
	$(MAKE) --no-print-directory -j2 venv edge-bin
	$(MAKE) --no-print-directory test-rust test-python

# The long fuzzing run: 10^6 inputs per wire and file decoder (`make test` runs a few thousand each).
fuzz:
	EXO_FUZZ_ITERS=$${EXO_FUZZ_ITERS:-1000000} cargo test --workspace --locked --test fuzz -- --nocapture --test-threads 2

demo: venv edge-bin
	$(CARGO_TARGET_DIR)/debug/exo-fleet demo --out out/demo

clean:
	rm -rf out
