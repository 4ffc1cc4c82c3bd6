# Fresh-machine set-up and the two README commands. TORCH_SPEC is overridable for CUDA users,
# e.g. `make test TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
PYTEST_ARGS ?= -m "not slow"

.PHONY: install install-test demo test test-all lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip -q
	$(PY) -m pip install -q $(TORCH_SPEC)
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

# The main job: the embedded default end to end (runs/demo/report/index.md). DEMO_ARGS, e.g. --fresh.
DEMO_ARGS ?=
demo: install
	$(VENV)/bin/fite demo $(DEMO_ARGS)

test: install-test
	$(PY) -m pytest $(PYTEST_ARGS)

test-all: install-test
	$(PY) -m pytest

lint: install-test
	$(VENV)/bin/ruff check src tests benchmarks

bench: install
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
