# nuTruck: `make benchmark` runs the default job on the shipped scenes, `make test` runs the tests.
# Both build .venv first (torch 2.13.0 CPU from the local wheel, then the package and its extras, which builds the
# C kernels where a C compiler exists: setup.py; it prints whether they were built).
# `make parity` (not part of `make test`) reruns every comparison with the real nuplan-devkit, built beside the
# project in $(PARITY_WORK) from the git directory $(DEVKIT_GIT_DIR) (tools/parity/README.md).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= runs/default
# the tests fail where the C kernels are not usable (0: allow the torch-only paths, e.g. without a compiler)
NUTRUCK_REQUIRE_FASTPATH ?= 1
# test processes (pytest-xdist, one test file per process at a time; 1: no xdist)
TEST_WORKERS ?= 2
KERNEL_SOURCES := setup.py $(shell find nutruck -name '*.c' -o -name '*.h')
PARITY_WORK ?= ../parity-work
DEVKIT_GIT_DIR ?=

.PHONY: venv test benchmark parity clean

$(BIN)/nutruck: pyproject.toml $(KERNEL_SOURCES)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip >/dev/null || true
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,ray,train]'
	$(BIN)/python -m nutruck._kernels
	touch $(BIN)/nutruck

venv: $(BIN)/nutruck

test: venv
	NUTRUCK_REQUIRE_FASTPATH=$(NUTRUCK_REQUIRE_FASTPATH) $(BIN)/python -m pytest -q $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

benchmark: venv
	$(BIN)/nutruck benchmark --planner expert --controller pure-pursuit --challenge all --out $(OUT)

parity: venv
	bash tools/parity/run_all.sh $(PARITY_WORK) $(DEVKIT_GIT_DIR)

clean:
	rm -rf $(VENV) runs nutruck/_clib*.so nutruck/_clib_build_error.txt
