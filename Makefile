# `make demo` and `make test` set everything up on a fresh machine (creating .venv on first use).
# torch==2.13.0 goes in first: it is the CPU build on this machine's disk; anything else would
# pull a multi-GB CUDA build. Prefer python3.11, which that wheel is built for.
PY ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/arpctl demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests

# the benchmarks that analyse a trained run (state_reliance.py RUN HELDOUT, coverage.py RUN,
# eval_speed.py RUN) need one
RUN_ANALYSES = benchmarks/state_reliance.py benchmarks/coverage.py benchmarks/eval_speed.py

bench: $(STAMP)
	for b in $(filter-out $(RUN_ANALYSES),$(wildcard benchmarks/*.py)); do $(BIN)/python $$b --quick || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache
