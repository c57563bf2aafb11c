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

.PHONY: install install-run run test lint paper bench sanitize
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

# The three extensions built with AddressSanitizer and UndefinedBehaviorSanitizer into
# build/sanitize (a copy of the tree: the in-place builds are untouched), then the fuzz and
# the extensions' own tests run on them. CPython itself is not instrumented: libasan is
# preloaded, and its leak check is off (the interpreter keeps memory at exit by design).
SAN_DIR := build/sanitize
SAN_FLAGS := -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer
SAN_PY := $(abspath $(BIN)/python)
SAN_TESTS := tests/test_qp_fuzz.py tests/test_qp_kernel.py tests/test_qp.py tests/test_sim_plant.py
sanitize: $(DEV_STAMP)
	rm -rf $(SAN_DIR) && mkdir -p $(SAN_DIR)
	cp -r setup.py pyproject.toml README.md LICENSE maglev_rt hal tests tools $(SAN_DIR)/
	mkdir -p $(SAN_DIR)/firmware && cp -r firmware/host $(SAN_DIR)/firmware/
	find $(SAN_DIR) -name '*.so' -delete
	cd $(SAN_DIR) && CFLAGS="$(SAN_FLAGS) -O1 -g" LDFLAGS="$(SAN_FLAGS)" \
		$(SAN_PY) setup.py -q build_ext --inplace --build-temp tmp
	cd $(SAN_DIR) && PYTHONPATH=. ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 \
		UBSAN_OPTIONS=print_stacktrace=1 \
		LD_PRELOAD="$$(gcc -print-file-name=libasan.so) $$(gcc -print-file-name=libubsan.so)" \
		$(SAN_PY) -m pytest -q -p no:cacheprovider $(SAN_TESTS) \
		"tests/test_rt.py::test_the_wait_sleeps_in_slices_and_releases_the_gil" \
		"tests/test_rt.py::test_a_signal_between_two_wait_slices_ends_the_wait_at_once"
