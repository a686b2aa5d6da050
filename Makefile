# Quickstart: `make run` (sets up and runs the main job), `make test` (sets up and runs the tests).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install run test bench bench-peers mutants clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,formats,cluster]"
	touch $(STAMP)

install: $(STAMP)

run: install
	$(VENV)/bin/coa-hybrid run --task CleanTrash --obstacles

test: install
	$(PY) -m pytest -q

# every ratio in one run: planning against mplib, the collision checks and IK, the policy, verification
bench: install .venv-peers/.installed-stamp
	$(PY) benchmarks/bench_peers.py
	$(PY) benchmarks/bench_planners.py
	$(PY) benchmarks/bench_policy.py --checkpoint checkpoints/coa_cleantrash
	$(PY) benchmarks/bench_verify.py

# mplib in its own environment (it pins numpy 1.26), then the comparison, query by query
.venv-peers/.installed-stamp:
	$(PYTHON) -m venv .venv-peers
	.venv-peers/bin/python -m pip install -q mplib==0.2.1
	touch $@

bench-peers: install .venv-peers/.installed-stamp
	$(PY) benchmarks/bench_peers.py

mutants: install  # outside CI: each safety mechanism turned off must make a test fail
	$(PY) -m tests.mutants

clean:
	rm -rf $(VENV) .venv-peers runs .pytest_cache .hypothesis
