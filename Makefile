# Entry points. `make run` = set up + materialise the whole asset graph (CPU profile);
# `make test` = set up + run the test suite (what .ci/run calls).
SHELL := /bin/bash
export MUJOCO_GL ?= egl
export SWEET_HOME ?= $(CURDIR)/.sweet
export DAGSTER_HOME ?= $(SWEET_HOME)/dagster
PY := .venv/bin/python

.PHONY: setup instance run test dev stale rebuild-stale bench lint

setup:
	./scripts/setup.sh

# the Dagster instance: $(DAGSTER_HOME), with the shipped pool limits unless it has a dagster.yaml of its own;
# a new instance lets as many simulation steps run at once as the profile has data workers (resources/pools.py)
instance:
	mkdir -p $(DAGSTER_HOME) && { [ -f $(DAGSTER_HOME)/dagster.yaml ] || { cp resources/dagster.yaml $(DAGSTER_HOME)/dagster.yaml \
	  && $(PY) -m resources.pools; }; }

run: setup instance
	$(PY) -m assets.main

# two pytest-xdist workers, a test file each at a time; the whole tiny graph is built once per session (conftest.py) and copied per module:
# 700 s on 2 cores for 246 tests (2026-12-18, twenty-first session; 877-935 s before the tiny graph was built once and copied per module), against ~1,250 s in one process for 219 (docs/BENCHMARKS.md)
test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=25 tests

dev: setup instance
	.venv/bin/dagster dev -w workspace.yaml

stale: setup instance
	$(PY) -m assets.stale

rebuild-stale: setup instance
	$(PY) -m assets.stale --materialize

bench: setup
	$(PY) -m benchmarks.experts --seeds 50
	$(PY) -m benchmarks.planner

lint: setup
	.venv/bin/ruff check .
