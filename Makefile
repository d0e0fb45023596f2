# Two commands do all set-up on a fresh clone: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
KERNEL_STAMP := $(VENV)/.kernel-stamp
VEHICLES ?= 5
SPEEDUP ?= 1
# `make run SIGNING_KEY=~/.uavcluster/signing.key`: emulator and service share one MAVLink 2 key.
SIGNING_KEY ?=
# pytest-xdist workers for `make test` (TEST_WORKERS=0: one process, as plain pytest)
TEST_WORKERS ?= 2

.PHONY: run test test-px4 test-docker lint bench-sim clean postgresql-server chromium

# The venv is rebuilt only when pyproject.toml changes, so a second run installs nothing.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

# numba compiles the emulator's flight kernel and the MPC's QP solver once (10-40 s on this machine)
# and caches them beside their sources; doing it here keeps that out of the first emulator start (and
# a test's heartbeat wait) and out of the first plan.
$(KERNEL_STAMP): $(STAMP) autopilot_sim/batch_kernel.py gcs/control/mpc_ipm_kernel.py
	$(PY) -c "from autopilot_sim.compiled_plant import warm_up; print(f'flight kernel ready ({warm_up():.1f} s)')"
	$(PY) -c "from gcs.control.mpc_ipm import warm_up; print(f'MPC QP solver ready ({warm_up():.1f} s)')"
	@touch $(KERNEL_STAMP)

run: $(KERNEL_STAMP)
	$(VENV)/bin/uavcluster up --vehicles $(VEHICLES) --world demo --speedup $(SPEEDUP) \
		$(if $(SIGNING_KEY),--signing-key-file $(SIGNING_KEY))

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# The emulator suite; the PX4 SITL tier (tests/px4) is skipped here even where PX4_SITL_BIN is set.
test: $(KERNEL_STAMP) lint postgresql-server chromium
	env -u PX4_SITL_BIN $(PY) -m pytest -q -rs -n $(TEST_WORKERS) --dist loadfile --durations=15; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no test: failing the run"; exit 1; fi; exit $$rc

# The PX4 SITL tier: real PX4 (SIH) instances; PX4_SITL_BIN is the px4 binary of a px4_sitl_default build.
test-px4: $(KERNEL_STAMP)
	@test -n "$(PX4_SITL_BIN)" || { echo "make test-px4: set PX4_SITL_BIN=/path/to/PX4-Autopilot/build/px4_sitl_default/bin/px4"; exit 2; }
	$(PY) -m pytest -q tests/px4 -rs; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no test: failing the run"; exit 1; fi; exit $$rc

# The Docker tier (tests/test_docker.py): builds docker/Dockerfile and runs docker/compose.yaml with
# every Compose found (v2 and 1.29), a mission flown to done; minutes, so never part of `make test`.
# Needs a running dockerd; base images: BASE_IMAGE/POSTGRES_IMAGE, else the local ones of
# docker/build-local-base.sh (built first when missing). See docker/README.md.
test-docker: $(STAMP)
	UAVCLUSTER_TEST_DOCKER=1 $(PY) -m pytest -q tests/test_docker.py -rs -s; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no test: failing the run"; exit 1; fi; exit $$rc

# The PostgreSQL tests start their own server from Debian's server binaries (tests/postgres.py). As
# root (CI), a missing server is installed here; otherwise, or if that fails, those tests skip and say why.
postgresql-server:
	@if [ "$$(id -u)" = 0 ] && ! command -v initdb >/dev/null && ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
	  echo "installing Debian's postgresql for the PostgreSQL tests"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  { apt-get install -y -q postgresql >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q postgresql >/dev/null; }; } \
	    || echo "could not install postgresql: the PostgreSQL tests will skip"; \
	fi

# The web console's browser tests (tests/test_console_browser.py) and `bench console` drive Debian's
# Chromium through Playwright. As root (CI), a missing /usr/bin/chromium is installed here; otherwise,
# or if that fails, the browser tests skip and say how to enable them.
chromium:
	@if [ "$$(id -u)" = 0 ] && ! test -x /usr/bin/chromium; then \
	  echo "installing Debian's chromium for the console's browser tests"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  { apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; }; } \
	    || echo "could not install chromium: the browser tests will skip"; \
	fi

bench-sim: $(KERNEL_STAMP)
	$(VENV)/bin/uavcluster bench sim --vehicles 200 --seconds 10 --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
