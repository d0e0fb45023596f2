"""Test-wide settings.

Hypothesis: no per-example deadline and no too_slow health check by default. On a loaded CI
machine (2 shared cores) a property test can be descheduled for a second; that says nothing about
the property, and Hypothesis would report it as a failure. Tests that set their own @settings
inherit these defaults for the fields they do not set. With CI=true the examples are derived
from each test's name instead of a random seed.
"""

import os

from hypothesis import HealthCheck, settings

# Under CI=true the examples are derandomized: a CI run must pass or fail the same way every
# time, so a property that fails does so on every run and on the developer's machine too.
settings.register_profile("ci", deadline=None, suppress_health_check=[HealthCheck.too_slow],
                          derandomize=os.environ.get("CI", "").lower() == "true")
settings.load_profile("ci")


# -- PostgreSQL (tests/postgres.py) ------------------------------------------------------------------
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def postgres_base_url():
    """A PostgreSQL server for the session, or a skip that says why there is none."""
    pytest.importorskip("psycopg", reason="psycopg is not installed (pip install -e '.[dev]')")
    from .postgres import postgres_server, server_binaries

    if os.environ.get("UAVCLUSTER_TEST_PG_URL"):
        yield None
        return
    if server_binaries() is None:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl): apt-get install postgresql "
                    "(make test does it when it runs as root)")
    with postgres_server() as base:
        yield base


@pytest.fixture
def postgresql_url(postgres_base_url):
    """An empty database of its own for each test (or UAVCLUSTER_TEST_PG_URL, as it is)."""
    from .postgres import create_database

    if postgres_base_url is None:
        return os.environ["UAVCLUSTER_TEST_PG_URL"]
    return create_database(postgres_base_url)
