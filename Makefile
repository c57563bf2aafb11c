# Two commands for a fresh clone: `make run` and `make test`. Both create .venv as needed.
# Two stamps: `make run` installs only what the daemon needs (the package and its
# dependencies); `make test` (and `make install`, lint, paper, bench) add the development
# extras (test tools, matplotlib, the benchmark solvers, playwright) on top.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
RUN_STAMP := $(VENV)/.installed-run
DEV_STAMP := $(VENV)/.installed-dev

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# setup.py builds the QP kernel, the simulated plant and the loop's wait (C); a changed source
# rebuilds them
KERNEL := setup.py maglev_rt/control/_qpkernel.c hal/_simplant.c firmware/host/plant.c \
	firmware/host/plant.h maglev_rt/runtime/_wait.c

$(RUN_STAMP): pyproject.toml $(KERNEL) | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $(RUN_STAMP)

$(DEV_STAMP): pyproject.toml $(KERNEL) | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(RUN_STAMP) $(DEV_STAMP)

.PHONY: install install-run run test lint paper bench
install: $(DEV_STAMP)

install-run: $(RUN_STAMP)

run: $(RUN_STAMP)
	$(BIN)/maglev-rt run --duration 10

test: $(DEV_STAMP)
	$(BIN)/python -m pytest -q

lint: $(DEV_STAMP)
	$(BIN)/ruff check . && $(BIN)/mypy && $(BIN)/lint-imports --no-cache

paper: $(DEV_STAMP)
	$(BIN)/python -m tools.reproduce_paper --out paper_out

bench: $(DEV_STAMP)
	$(BIN)/python -m tools.bench --json bench.json --out BENCHMARKS.md
