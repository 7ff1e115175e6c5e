# Two entry points: `make run` (main job on the embedded default scenario) and
# `make test` (whole test suite). Each creates .venv if missing and installs
# the package with its test extras first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: run test install bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e ".[test]"
	$(BIN)/python -c "import mtjax, sumo_shell, experiments, libsumo, jax" 
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/mtjax run

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m benchmarks.shell_overhead --json
	$(BIN)/python -m benchmarks.kernels --json

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
