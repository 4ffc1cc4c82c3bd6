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

# The main job (until `fite demo` lands: build the embedded body, a motion, and a contact sheet).
demo: install
	$(VENV)/bin/fite body --out out/demo/body.npz
	$(VENV)/bin/fite motion --procedural walk --seconds 2 --body out/demo/body.npz --out out/demo/walk.npz
	$(VENV)/bin/fite render out/demo/body.npz --motion out/demo/walk.npz --frames 0:60:6 --out out/demo/walk.png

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
