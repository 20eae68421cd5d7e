# Everything installs itself into .venv from nothing but python3: first the exact versions of
# requirements.lock (with their hashes; made for CPython 3.11 on x86_64 Linux by `make lock`),
# then drifteval itself without resolving anything (`--no-deps`), so a fresh clone gives the
# same packages, and the same rows, as the commit that made the lock. pyproject.toml keeps the
# ranges for people who install the library.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
UV_VERSION := 0.13.15

.PHONY: install test lint demo bench lock clean

install: $(STAMP)

$(STAMP): pyproject.toml $(LOCK) Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --only-binary=:all: -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check drifteval tests examples

demo: $(STAMP)
	$(BIN)/drifteval demo

bench: $(STAMP)
	$(BIN)/drifteval bench plant
	$(BIN)/drifteval bench mpc
	$(BIN)/drifteval bench qp
	$(BIN)/drifteval bench loop
	$(BIN)/drifteval bench store 100000
	$(BIN)/drifteval bench startup

# Re-resolve the lock after a change of pyproject.toml's dependencies (uv in a throwaway venv).
lock:
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet uv==$(UV_VERSION)
	.venv-lock/bin/uv pip compile pyproject.toml --extra test --extra dask --extra lint --generate-hashes \
	    --python-version 3.11 --python-platform x86_64-unknown-linux-gnu -o $(LOCK)
	rm -rf .venv-lock

clean:
	rm -rf $(VENV) .pytest_cache
