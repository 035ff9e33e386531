# Two entry points: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv on first use (python3 -m venv, then pip install -e '.[dev]').
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,tune]'
	touch $(STAMP)

demo: $(STAMP)
	mkdir -p out
	$(BIN)/python -m services.sim --inprocess --scenario lab --summary out/summary.json --plot out/lab.png --trace out/trace.npz

test: $(STAMP)
	bash firmware/build_and_test.sh
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check common services tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_controller.py --json out/bench_controller.json

clean:
	rm -rf $(VENV) out build .pytest_cache
