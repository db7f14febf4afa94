# nuTruck: `make benchmark` runs the default job on the shipped scenes, `make test` runs the tests.
# Both build .venv first (torch 2.13.0 CPU from the local wheel, then the package and its extras).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= runs/default

.PHONY: venv test benchmark clean

$(BIN)/nutruck: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip >/dev/null || true
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,ray]'
	touch $(BIN)/nutruck

venv: $(BIN)/nutruck

test: venv
	$(BIN)/python -m pytest -q

benchmark: venv
	$(BIN)/nutruck benchmark --planner expert --controller pure-pursuit --challenge all --out $(OUT)

clean:
	rm -rf $(VENV) runs
