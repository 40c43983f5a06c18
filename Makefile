# Two commands do all set-up on a fresh machine:
#   make run    creates .venv if missing, installs, runs the main job: the twin (sim node + monitor) on the
#               paper's continuous scene, writing run/run.mcap, run/run.rrd, run/summary.json
#   make test   creates .venv if missing, installs, runs the tests
#   make lint   the same set-up, then ruff (lint and formatting) and mypy (the typed API)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
SCENE ?= config/paper_continuous.yaml

.PHONY: run run-headless test lint install clean bench

$(STAMP): pyproject.toml tools/build_interfaces.py $(wildcard interfaces/*/* interfaces/*/*/*)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@echo "building tf2_msgs, the ROS 2 interfaces that no wheel provides (skipped when up to date)"
	$(PY) tools/build_interfaces.py
	@echo "compiling the simulation kernels into the numba cache (once per install)"
	$(PY) -c "from tsm_sim.simulator import warm_up; print(f'compiled in {warm_up():.1f} s')"
	@touch $(STAMP)

install: $(STAMP)

# the twin is seen by processes on this host only, unless ROS_AUTOMATIC_DISCOVERY_RANGE says otherwise
run: export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
run: $(STAMP)
	$(VENV)/bin/tsm-twin $(SCENE) --out run --overwrite

run-headless: $(STAMP)
	$(VENV)/bin/tsm-sim run $(SCENE) --json run_summary.json --plot run_efficiency.png

test: $(STAMP)
	$(PY) -m pytest -q tests

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

clean:
	rm -rf $(VENV) build *.egg-info run_summary.json run_efficiency.png run
