# rthcp developer entry points. Everything runs inside .venv (created on demand).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv demo demo-headless test bench bench-learning clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The main job: the live ROS 2 graph (bridge on the twin, planner, executor, learner,
# recorder as separate processes) learning the swing-up in real time for 15 minutes.
demo: venv
	$(PY) -m rthcp_ros.demo_graph --output runs/demo --minutes 15

# The same learning headless, in virtual time (rthcp train + evaluate, 7.5k steps).
demo-headless: venv
	$(PY) -m rthcp_core.headless.cli demo --output runs/demo_headless

test: venv
	$(PY) -m pytest -q test --ignore=test/benchmarks

# Speed and learning benchmarks; they print their figures (record them in BENCHMARKS.md).
# The full learning study (3 seeds, d = 1 and 2) is `make bench-learning` (about 2 h).
bench: venv
	$(PY) -m pytest -q -s $(sort $(wildcard test/benchmarks/bench_*.py))

bench-learning: venv
	$(PY) test/benchmarks/bench_learning.py --seeds 0 1 2 --delays 1 2 --steps 20000

clean:
	rm -rf build install log runs .pytest_cache
