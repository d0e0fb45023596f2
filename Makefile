# Two commands do all set-up on a fresh clone: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
VEHICLES ?= 5
SPEEDUP ?= 1

.PHONY: run test lint bench-sim clean

# The venv is rebuilt only when pyproject.toml changes, so a second run installs nothing.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/uavcluster up --vehicles $(VEHICLES) --world demo --speedup $(SPEEDUP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP) lint
	$(PY) -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no test: failing the run"; exit 1; fi; exit $$rc

bench-sim: $(STAMP)
	$(VENV)/bin/uavcluster bench sim --vehicles 200 --seconds 10 --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
