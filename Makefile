# Two entry points: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv on first use (python3 -m venv, then pip install -e '.[dev,tune]'). The dev extra brings
# CMake and Ninja for the firmware core, so the system needs only Python, a C compiler and make.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The venv's bin first on PATH for the firmware build (its cmake, ctest and ninja).
VENV_PATH := $(abspath $(BIN)):$(PATH)

.PHONY: demo test firmware lint bench clean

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

# The firmware's C core: host build + sanitizer tests, then the RV32IMC cross build (skipped with one line
# when riscv64-unknown-elf-gcc is missing; an error with UP2SPEED_REQUIRE_CROSS=1).
firmware: $(STAMP)
	PATH="$(VENV_PATH)" bash firmware/build_and_test.sh

test: firmware
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check common services deploy tests benchmarks
	$(BIN)/ruff format --check common services deploy tests benchmarks
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_controller.py --json out/bench_controller.json
	$(BIN)/python benchmarks/bench_runtime.py --json out/bench_runtime.json
	$(BIN)/python benchmarks/bench_perception.py --json out/bench_perception.json
	$(BIN)/python benchmarks/bench_tuner.py --json out/bench_tuner.json

clean:
	rm -rf $(VENV) out build .pytest_cache .cache
