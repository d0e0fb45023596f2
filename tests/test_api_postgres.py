"""The service on PostgreSQL instead of SQLite: a mission, its samples and a restart.

The server is the session's (tests/postgres.py: started from Debian's PostgreSQL binaries), or
the empty database UAVCLUSTER_TEST_PG_URL names; without either the test skips and says why.
"""

from __future__ import annotations

import pytest

from .stack import run_stack
from .test_api_e2e import _sites

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(600)]


def test_water_mission_and_restart_on_postgresql(tmp_path, postgresql_url):
    with run_stack(tmp_path, vehicles=2, speedup=4.0, db_url=postgresql_url) as stack:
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
