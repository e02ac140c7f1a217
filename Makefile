# `make demo` and `make test` do all the set-up on a fresh machine.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench results clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/mcep demo

# Two test processes (pytest-xdist): CI's two cores; TEST_WORKERS=0 runs them in this one.
TEST_WORKERS ?= 2
# How many of the slowest tests pytest lists (0: every test, to see where the time goes).
DURATIONS ?= 25

test: $(VENV)/.installed
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --durations=$(DURATIONS)

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests benchmarks

results: $(VENV)/.installed
	$(BIN)/mcep results

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/td3bc_throughput.py

clean:
	rm -rf $(VENV)
