"""mission.evaluate: sample arrays (as the API stores them) in, results and artefacts out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mission.errors import MissionError
from mission.evaluate import evaluate_mission, evaluate_watershed_samples, water_site_means
from mission.plan import MissionPlan, VehicleLeg

ORIGIN = (30.2741, 120.1551, 10.0)
AREA = [[0.0, 0.0], [0.0, 60.0], [90.0, 60.0], [90.0, 0.0], [0.0, 0.0]]


def samples(rows):
    """rows: (vehicle, t, name, value, n, e, d, site)"""
    cols = list(zip(*rows, strict=True))
    return {"vehicle": np.array(cols[0], int), "time_s": np.array(cols[1], float),
            "name": np.array(cols[2], dtype=object), "value": np.array(cols[3], float),
            "ned_m": np.column_stack(cols[4:7]).astype(float), "site": np.array(cols[7], int)}


def dust(field, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for k, (n, e) in enumerate(rng.uniform([0, 0], [90, 60], size=(300, 2))):
        rows.append((1 + k % 2, float(k), "PM25", field(n, e) + 0.1 * rng.standard_normal(), n, e, -20.0, -1))
    rows.append((1, 0.0, "TRACK", 0.0, 0.0, 0.0, 0.0, -1))  # other names are ignored by the dust evaluation
    return samples(rows)


def dust_plan():
    return MissionPlan("dust_monitoring", ORIGIN, [VehicleLeg(1, [[0, 0], [90, 0]], 20, 24, 8)],
                       extra={"area_ne": AREA})


def test_dust_map_comparison_and_artifacts():
    def before(n, e):
        return 45.0 + 3.0 * np.exp(-((n - 45) ** 2 + (e - 30) ** 2) / 800)

    def after(n, e):
        return before(n, e) - 10.0

    plan = dust_plan()
    b = evaluate_mission(plan, {"phase": "before", "cell_m": 10}, dust(before))
    g = b.result["survey"]["grid_stats"]
    assert 44.5 < g["min"] < 45.5 and 47.0 < g["max"] < 48.5
    assert b.artifacts["map.png"][1][:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(b.artifacts["result.geojson"][1])
    assert doc["type"] == "FeatureCollection" and any(f["geometry"]["type"] == "Polygon" for f in doc["features"])
    a = evaluate_mission(plan, {"phase": "after", "cell_m": 10}, dust(after, seed=1),
                         before_samples=({"phase": "before", "cell_m": 10}, plan, dust(before)))
    assert a.result["comparison"]["mean_reduction_ugm3"] == pytest.approx(10.0, abs=0.3)
    assert a.artifacts["map.png"][1][:4] == b"\x89PNG"


def test_dust_needs_readings():
    with pytest.raises(MissionError, match="PM2.5 readings"):
        evaluate_mission(dust_plan(), {}, samples([(1, 0.0, "PM25", 40.0, 1.0, 1.0, -20.0, -1)]))


def water_rows(site, values, vehicle=1):
    return [(vehicle, 0.0, k, v, 10.0 * site, 0.0, -5.0, site) for k, v in values.items()]


CLEAN = {"pH": 7.1, "COD": 10.0, "TP": 0.05, "NH3N": 0.15, "DO": 6.5}
DIRTY = {"pH": 7.0, "COD": 22.0, "TP": 0.16, "NH3N": 1.0, "DO": 3.7}


def water_plan():
    return MissionPlan("water_sampling", ORIGIN, [VehicleLeg(1, [[10, 0], [20, 0], [30, 0]], 5, 9, 8, [0, 1, 2],
                                                            [1, 2, 3], 3)],
                       extra={"sites": {"1": [10, 0], "2": [20, 0], "3": [30, 0]}})


def test_water_classes_per_site_and_missing_sites():
    rows = water_rows(1, CLEAN) + water_rows(2, DIRTY) + water_rows(2, DIRTY)  # site 2 sampled twice
    rows += [(1, 0.0, "pH", 7.0, 30.0, 0.0, -5.0, 3)]  # site 3 incomplete: not evaluated
    ev = evaluate_mission(water_plan(), {"period": "normal", "watershed": "w"}, samples(rows))
    r = ev.result
    assert r["sites_sampled"] == [1, 2] and r["sites_missing"] == [3]
    by_site = {s["site"]: s for s in r["evaluation"]["sites"]}
    assert by_site[2]["mild_pollution"] and by_site[2]["pi"] > 0.4 > by_site[1]["pi"]
    doc = json.loads(ev.artifacts["result.geojson"][1])
    assert {f["properties"]["site"] for f in doc["features"]} == {1, 2}
    assert ev.artifacts["map.png"][1][:4] == b"\x89PNG"


def test_watershed_combines_periods_from_missions():
    normal = samples(water_rows(1, CLEAN) + water_rows(2, DIRTY))
    dry = samples(water_rows(1, {**CLEAN, "NH3N": 0.3}) + water_rows(2, DIRTY))
    out = evaluate_watershed_samples("w", [(1, "normal", "river", normal), (2, "dry", "river", dry)])
    assert out["missions"] == [1, 2]
    site1 = next(s for s in out["evaluation"]["sites"] if s["site"] == 1)
    assert set(site1["period_weights"]) == {"annual", "normal", "dry"} and site1["annual_derived"]
    assert water_site_means(normal)[2] == pytest.approx(DIRTY)
    with pytest.raises(MissionError, match="mixes river and lake"):
        evaluate_watershed_samples("w", [(1, "normal", "river", normal), (2, "dry", "lake", dry)])


def test_patrol_separation_and_coverage():
    t = np.linspace(0, 60, 121)
    rows = []
    for k, tk in enumerate(t):
        rows.append((1, tk, "TRACK", 0.0, 1.5 * tk, 10.0, -20.0, -1))
        rows.append((2, tk, "TRACK", 0.0, 1.5 * tk, 16.0, -20.0, -1))
        if k % 4 == 0:
            rows.append((777, tk, "INTRUDER", 6.0, 200.0, 200.0, -50.0, -1))
    plan = MissionPlan("patrol", ORIGIN, [VehicleLeg(1, [], 20, 24, 6), VehicleLeg(2, [], 20, 28, 6)],
                       route_ne=[[0, 13], [90, 13]], extra={"area_ne": AREA, "laps": 1, "formation": "line"})
    ev = evaluate_mission(plan, {"sensor_radius_m": 30}, samples(rows))
    r = ev.result
    assert r["min_separation_m"] == pytest.approx(6.0, abs=1e-6) and r["min_separation_pair"] == [1, 2]
    # footprints reach east 16 + 30 = 46 m of the 60 m wide area: about three quarters of it
    assert 70 < r["coverage_percent"] < 80 and r["encounter_count"] == 0
    assert json.loads(ev.artifacts["result.geojson"][1])["features"][0]["geometry"]["type"] == "LineString"
