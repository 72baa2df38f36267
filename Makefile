# piezowatch: `make demo` and `make test` are the whole quick start.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DURATION ?= 60

.PHONY: setup demo test soak bench doctest clean

setup: $(STAMP)

$(STAMP): pyproject.toml deploy/setup-system.sh
	bash deploy/setup-system.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	$(BIN)/python -m piezowatch.models.jit   # numba compiles the kernels once (~45 s on 2 cores), cached
	touch $(STAMP)

demo: setup
	$(BIN)/piezowatch demo --duration $(DURATION)

test: setup
	$(BIN)/python -m pytest -n 2 -m "not soak" $(PYTEST_ARGS)

doctest: setup
	$(BIN)/python -m pytest -q tests/test_doctests.py $(PYTEST_ARGS)

soak: setup
	$(BIN)/python -m pytest -m soak $(PYTEST_ARGS)

bench: setup
	$(BIN)/python bench/run.py
	$(BIN)/python bench/bench_estimator.py
	$(BIN)/python bench/bench_alerts.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .hypothesis
