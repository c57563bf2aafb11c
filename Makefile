# Two commands for a fresh clone: `make run` and `make test`. Both create .venv as needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

.PHONY: install run test lint paper bench
install: $(STAMP)

run: $(STAMP)
	$(BIN)/maglev-rt run --duration 10

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/mypy && $(BIN)/lint-imports --no-cache

paper: $(STAMP)
	$(BIN)/python -m tools.reproduce_paper --out paper_out

bench: $(STAMP)
	$(BIN)/python -m tools.bench --json bench.json --out BENCHMARKS.md
