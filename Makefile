# rthcp developer entry points. Everything runs inside .venv (created on demand).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv demo test bench clean

venv: $(STAMP)

$(STAMP): requirements.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: venv
	$(PY) -m rthcp_core.cli demo --output runs/demo

test: venv
	$(PY) -m pytest -q test --ignore=test/benchmarks

bench: venv
	$(PY) -m pytest -q -s test/benchmarks

clean:
	rm -rf build install log runs .pytest_cache
