# Quickstart: `make run` (sets up and runs the main job), `make test` (sets up and runs the tests).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install run test bench mutants clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

run: install
	$(VENV)/bin/coa-hybrid run --task CleanTrash --obstacles

test: install
	$(PY) -m pytest -q

bench: install
	$(PY) benchmarks/bench_planners.py
	$(PY) benchmarks/bench_policy.py --checkpoint checkpoints/coa_cleantrash
	$(PY) benchmarks/bench_verify.py

mutants: install  # outside CI: each safety mechanism turned off must make a test fail
	$(PY) -m tests.mutants

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
