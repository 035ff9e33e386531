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

# Two cars, one controller process each, over Zenoh on this machine; summary, latency table and a
# Rerun recording (open it with: .venv/bin/rerun out/demo.rrd). Then the same scenario in process, as a plot.
demo: $(STAMP)
	mkdir -p out
	$(BIN)/python -m services.sim --scenario lab --cars 2 --summary out/summary.json --rerun save:out/demo.rrd
	$(BIN)/python -m services.sim --inprocess --scenario lab --cars 2 --plot out/lab.png --quiet

test: $(STAMP)
	bash firmware/build_and_test.sh
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check common services tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_controller.py --json out/bench_controller.json
	$(BIN)/python benchmarks/bench_runtime.py --json out/bench_runtime.json
	$(BIN)/python benchmarks/bench_perception.py --json out/bench_perception.json
	$(BIN)/python benchmarks/bench_tuner.py --json out/bench_tuner.json

clean:
	rm -rf $(VENV) out build .pytest_cache
