"""Water beyond the class V limits (劣V) through the API and `uavcluster mission watershed`: a
finished water mission stored in a real SQLite file, its watershed evaluated in-process."""

from __future__ import annotations

import asyncio

import httpx

from api.app import create_app
from api.auth import add_officer
from api.client_cli import _water_lines
from api.db import Mission, Sample
from api.service import Service, ServiceSettings
from mission.water_eval import INDICATORS

SITES = {1: {"pH": 7.0, "COD": 55.0, "TP": 0.6, "NH3N": 3.0, "DO": 1.2},  # beyond every class V limit
         2: {"pH": 7.2, "COD": 12.0, "TP": 0.08, "NH3N": 0.3, "DO": 6.5}}  # class II


async def _watershed(tmp_path) -> httpx.Response:
    settings = ServiceSettings(db_url=f"sqlite:///{tmp_path / 'water.db'}", origin=(30.2741, 120.1551, 10.0))
    svc = Service(settings)
    try:
        with svc.sessions() as s:
            token = add_officer(s, "reader", "observer")
            m = Mission(kind="water_sampling", owner="reader", status="done", vehicle_progress={},
                        spec={"watershed": "grey-river", "period": "dry", "waterbody": "river"})
            s.add(m)
            s.flush()
            s.add_all(Sample(mission_id=m.id, vehicle_id=1, time_s=float(site), name=name, value=values[name],
                             north_m=0.0, east_m=0.0, down_m=-5.0, site_id=site)
                      for site, values in SITES.items() for name in INDICATORS)
            s.commit()
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app(settings, svc)),
                                     base_url="http://service/api/v1",
                                     headers={"Authorization": f"Bearer {token}"}) as c:
            return await c.get("/watersheds/grey-river/evaluation")
    finally:
        svc.engine.dispose()


def test_the_api_and_the_cli_report_worse_than_v_as_its_own_class(tmp_path):
    r = asyncio.run(_watershed(tmp_path))
    assert r.status_code == 200, r.text
    ev = r.json()["evaluation"]
    by_site = {s["site"]: s for s in ev["sites"]}
    assert (by_site[1]["class"], by_site[1]["class_label"], by_site[1]["class_number"]) == ("worse_than_V", "劣V", 6)
    assert by_site[2]["class"] == "II"
    assert ev["class_counts"] == {"I": 0, "II": 1, "III": 0, "IV": 0, "V": 0, "worse_than_V": 1}
    lines = _water_lines(ev)
    assert "sites per class: I 0, II 1, III 0, IV 0, V 0, 劣V 1" in lines
    assert any(line.startswith("  site   1: class 劣V") for line in lines)
