# Two commands for a newcomer: `make run` (the paper's experiment, quick preset) and `make test`.
# `make notebook` opens the notebooks in JupyterLab on the same venv.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RUN_DIR ?= runs/quick-$(shell date +%Y%m%d-%H%M%S)
PRESET ?= quick
# JupyterLab refuses to start as root (containers, CI) unless told it may.
JUPYTER_FLAGS ?= $(if $(filter 0,$(shell id -u)),--allow-root)

.PHONY: run test test-fast test-tiers lint paper mission polar notebook clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(VENV)/.installed $@

$(VENV)/.installed-notebooks: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[notebooks]'
	touch $(VENV)/.installed $@

run: $(VENV)/.installed
	$(BIN)/skylight-jax run --preset $(PRESET) --out $(RUN_DIR)

paper: $(VENV)/.installed
	$(BIN)/skylight-jax run --preset paper --out runs/paper-$(shell date +%Y%m%d-%H%M%S)

mission: $(VENV)/.installed
	$(BIN)/skylight-jax run --preset mission --out runs/mission-$(shell date +%Y%m%d-%H%M%S)

polar: $(VENV)/.installed
	$(BIN)/skylight-jax run --preset polar --out runs/polar-$(shell date +%Y%m%d-%H%M%S)

notebook: $(VENV)/.installed-notebooks
	$(BIN)/jupyter lab $(JUPYTER_FLAGS) notebooks/

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check skylight_jax tests experiments

# Test workers (pytest-xdist processes; each test file runs whole in one of them, so its
# module fixtures are built once). Two suit the project's 2-core machine; `TEST_WORKERS=1`
# runs in this process, without xdist.
TEST_WORKERS ?= 2
PYTEST_WORKERS := $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

# The whole suite (CI runs this). Measured on the 2-core machine from a fresh clone, quiet:
# 15 min on two workers (2026-12-24; 41 min in one process); `make test-fast` (2 min 48 s) is
# the inner loop.
test: lint
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q $(PYTEST_WORKERS)

# The inner loop after every change: unit tests and the tiny pipeline, no test marked slow
# (subprocess runs, distributed workers, notebooks, preset-scale checks, and every test
# measured at 3 s or more: tests/slow_tests.txt).
test-fast: lint
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q -m "not slow" $(PYTEST_WORKERS)

# Re-measure the tiers: the whole suite, tests/slow_tests.txt from its timings, then the
# fast tier once more for the fixture setups that moved into it (tests/helpers/tier.py).
test-tiers: $(VENV)/.installed-dev
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q --junitxml=.pytest_cache/all.xml
	$(BIN)/python tests/helpers/tier.py .pytest_cache/all.xml --fresh
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q -m "not slow" --junitxml=.pytest_cache/fast.xml
	$(BIN)/python tests/helpers/tier.py .pytest_cache/fast.xml

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
