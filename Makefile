# Quick start: `make run` serves the shipped model at http://127.0.0.1:8000; `make test` runs
# the test suite. Both create .venv on first use.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: run test lint install install-test bench rules results clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(TEST_STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

install: $(STAMP)
install-test: $(TEST_STAMP)

run: $(STAMP)
	$(PY) -m uvicorn app.main:app --host $(HOST) --port $(PORT)

test: $(TEST_STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(TEST_STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) bench/env_speed.py

rules: $(STAMP)
	$(PY) -m tbmsim evaluate-rules --episodes 100

# The held-out comparison of every shipped model, one table per site (docs/results.md). The
# stored evaluations of the manifests (the same seeds and code as `python -m trainer evaluate`);
# `make results RESULTS_ARGS=` plays all the episodes again (about 15 minutes on 2 cores).
SHIPPED_MODELS := critic-plan-0 td3-cpu-default site-9.4m-250k site-10m-300k site-12.3m-40k
RESULTS_ARGS ?= --from-manifests
results: $(STAMP)
	$(PY) -m trainer results $(SHIPPED_MODELS) --episodes 100 $(RESULTS_ARGS) --out docs/results.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
