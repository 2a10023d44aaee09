# Quick start:  make repro   (set up .venv, run the whole pipeline: the runs in parallel, then dvc repro)
#               make test    (set up .venv, run the test suite)
# PYTHON=python3.12 make ... picks the interpreter (3.11, 3.12 or 3.13; default: python3).
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup repro test test-fast bench test-pythons check-python

setup: $(STAMP)

# before anything is created: an interpreter outside 3.11-3.13 is named with what to do
check-python:
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 11) <= v < (3, 14) else \
	"$(PYTHON) is Python %d.%d; this project needs 3.11, 3.12 or 3.13 (lanelet2 1.2.3 has wheels for no other): " \
	"run make with PYTHON=python3.12 (or another of them)" % v)' 2>&1 || { command -v $(PYTHON) >/dev/null || \
	echo "$(PYTHON): not found; run make with PYTHON= a Python 3.11, 3.12 or 3.13"; exit 1; } >&2

# TORCH_INDEX=https://download.pytorch.org/whl/cpu: torch==2.13.0's CPU build from PyTorch's own index, and none
# of the lock's CUDA packages (which pip otherwise installs on 3.12/3.13, Linux x86_64, for PyPI's CUDA build)
PIP := $(VENV)/bin/pip install --quiet --disable-pip-version-check
$(STAMP): requirements.lock pyproject.toml | check-python
	$(PYTHON) -m venv $(VENV)
ifdef TORCH_INDEX
	$(PIP) torch==2.13.0 --index-url $(TORCH_INDEX) --extra-index-url https://pypi.org/simple
	grep -vE '^(nvidia-|cuda-|triton==)' requirements.lock > $(VENV)/requirements-cpu.lock
	$(PIP) -r $(VENV)/requirements-cpu.lock
else
	$(PIP) -r requirements.lock
endif
	$(PIP) --no-deps --no-build-isolation -e .
	touch $(STAMP)

# the stale training runs at once on Dask (WORKERS local processes, default: the cores; or SWEEP_ARGS=--address
# tcp://HOST:PORT of a cluster), each recorded in dvc.lock; then `dvc repro` does the rest (aggregate, reports/);
# then README.md's generated blocks (results, profiles) from the new reports/
repro: $(STAMP)
	. $(VENV)/bin/activate && h2c-stage sweep $(if $(WORKERS),--workers $(WORKERS)) $(SWEEP_ARGS) && dvc repro && \
	h2c-report readme

# the suite on every core (pytest-xdist; a module's tests on one worker, the modules in tests/conftest.py's order;
# the end-to-end modules share one tiny repository, built once). One worker more than cores: the suite's end-to-end
# tests spend part of their time waiting (on DVC's subprocesses, the Dask sweep, the shared repository's lock),
# and the extra worker fills that time: 286 s against 317 s with one worker per core, 2 vCPUs.
# Python writes bytecode (__pycache__, git- and DVC-ignored) even where PYTHONDONTWRITEBYTECODE is set: the suite
# starts about 100 Python processes (stages, DVC, h2c-report), and without it each compiled the project's modules
# again (0.13 s of a tiny training stage's 3.3 s).
TEST_WORKERS ?= $(shell echo $$(( $$(nproc) + 1 )))
TEST_ENV := env -u PYTHONDONTWRITEBYTECODE
test: $(STAMP)
	. $(VENV)/bin/activate && $(TEST_ENV) python -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# the edit-test loop: everything but the tests marked slow (DVC repositories, every map simulated); it waits on
# nothing, so one worker per core and xdist's own order (modules with the most tests first: 64 s against 88 s)
test-fast: $(STAMP)
	. $(VENV)/bin/activate && $(TEST_ENV) python -m pytest -n auto --dist loadfile -m "not slow"

# the test suite on every Python 3.11-3.13 found (PATH, then pyenv), each in a fresh clone of HEAD; for a
# maintainer before a release (CI tests 3.11 only: its time limit)
test-pythons:
	bash .ci/test-pythons

bench: $(STAMP)
	. $(VENV)/bin/activate && python benchmarks/bench_preprocess.py --profile default && python benchmarks/bench_learners.py
