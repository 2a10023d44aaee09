# Quick start:  make repro   (set up .venv, run the whole pipeline: the runs in parallel, then dvc repro)
#               make test    (set up .venv, run the test suite)
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup repro test bench

setup: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -r requirements.lock
	$(VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

# the stale training runs at once on Dask (WORKERS local processes, default: the cores; or SWEEP_ARGS=--address
# tcp://HOST:PORT of a cluster), each recorded in dvc.lock; then `dvc repro` does the rest (aggregate, reports/)
repro: $(STAMP)
	. $(VENV)/bin/activate && h2c-stage sweep $(if $(WORKERS),--workers $(WORKERS)) $(SWEEP_ARGS) && dvc repro

test: $(STAMP)
	. $(VENV)/bin/activate && python -m pytest

bench: $(STAMP)
	. $(VENV)/bin/activate && python benchmarks/bench_preprocess.py --profile default && python benchmarks/bench_learners.py
