"""The service on PostgreSQL instead of SQLite: a mission, its samples and a restart.

Runs only where UAVCLUSTER_TEST_PG_URL names an empty database (e.g.
postgresql+psycopg://postgres@/uavc?host=/tmp&port=54329) and psycopg is installed.
"""

from __future__ import annotations

import os

import pytest

from .stack import run_stack
from .test_api_e2e import _sites

PG_URL = os.environ.get("UAVCLUSTER_TEST_PG_URL")
pytestmark = [pytest.mark.sitl, pytest.mark.timeout(600),
              pytest.mark.skipif(not PG_URL, reason="set UAVCLUSTER_TEST_PG_URL to a PostgreSQL database")]


def test_water_mission_and_restart_on_postgresql(tmp_path):
    pytest.importorskip("psycopg")
    with run_stack(tmp_path, vehicles=2, speedup=4.0, db_url=PG_URL) as stack:
        c = stack.client(stack.commander)
        r = c.post("/missions", json={"type": "water_sampling", "vehicles": 1, "sites": _sites(stack, [11, 12]),
                                      "period": "normal", "watershed": "pg", "speed_mps": 10, "altitude_m": 5,
                                      "hover_s": 2})
        assert r.status_code == 201, r.text
        m = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 240)
        assert m["status"] == "done", m["message"]
        assert m["samples"] == 10
        stack.service.stop()
        stack.service.start(2)
        c = stack.client(stack.commander)
        assert c.get(f"/missions/{m['id']}/result").json()["sites_sampled"] == [11, 12]
        assert any(a["action"] == "mission.create" for a in c.get("/audit").json())
