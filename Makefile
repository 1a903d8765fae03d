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

.PHONY: venv test test-rust test-python lint demo clean

venv: $(VENV)/.installed

$(VENV)/.installed: training/pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet -e 'training[test]'
	@touch $@

lint:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets --locked -- -D warnings

test-rust:
	cargo test --workspace --locked

test-python: venv
	$(VENV)/bin/python -m pytest -q training/tests

test: venv lint test-rust test-python

demo: venv
	cargo build --locked -p exo-edge --bin exo-edge
	$(CARGO_TARGET_DIR)/debug/exo-edge demo --out out/demo

clean:
	rm -rf out
