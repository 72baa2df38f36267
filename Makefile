# piezowatch: `make demo` and `make test` are the whole quick start.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
DURATION ?= 60

.PHONY: setup setup-test demo test soak bench doctest clean

# The Python environment only: what the demo and the monitor need.
setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e .
	touch $(STAMP)

# Plus the test tools and the Debian packages the integration tests use (deploy/setup-system.sh).
setup-test: $(TEST_STAMP)

$(TEST_STAMP): $(STAMP) pyproject.toml deploy/setup-system.sh
	bash deploy/setup-system.sh
	$(BIN)/pip install -q -e '.[test]'
	touch $(TEST_STAMP)

demo: setup
	$(BIN)/piezowatch demo --duration $(DURATION)

test: setup-test
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m "not soak" $(PYTEST_ARGS)

doctest: setup-test
	$(BIN)/python -m pytest -q tests/test_doctests.py $(PYTEST_ARGS)

soak: setup-test
	$(BIN)/python -m pytest -m soak $(PYTEST_ARGS)

bench: setup-test
	$(BIN)/python bench/run.py
	$(BIN)/python bench/bench_estimator.py
	$(BIN)/python bench/bench_alerts.py
	$(BIN)/python bench/bench_report.py
	$(BIN)/python bench/bench_cluster.py
	$(BIN)/python bench/bench_recorder.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .hypothesis
