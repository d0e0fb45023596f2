"""`uavcluster bench api` end to end: its own stack (emulator + service + SQLite), a short open-loop run."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from bench import bench_api

KEYS = {"requests", "errors", "rps", "p50_ms", "p99_ms", "submit_to_first_setpoint_ms",
        "submit_to_first_setpoint_ms_all", "submissions", "target_rps", "seconds"}


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_api.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.sitl
@pytest.mark.timeout(120)
def test_short_run_on_its_own_stack(capsys):
    rc = bench_api.run(_args("--vehicles", "3", "--seconds", "5", "--rps", "30", "--clients", "8",
                             "--submissions", "1", "--json"))
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, out
    result = json.loads(out[-1])
    assert result.keys() >= KEYS, KEYS - result.keys()
    assert result["errors"] == 0, result["error_kinds"]
    assert result["requests"] >= 150  # 5 s at 30 req/s, plus the submission and its polls
    assert result["reads"] == 150 and result["submissions"] == 1
    # Open loop: read i is due at t0 + i/rps, so the achieved rate can never beat the offered one.
    # How close it gets is speed, which load decides (that belongs in bench/, not in a test).
    assert 0 < result["rps"] <= 31
    assert 0 < result["p50_ms"] <= result["p99_ms"]
    setpoint = result["submit_to_first_setpoint_ms"]
    assert isinstance(setpoint, float) and math.isfinite(setpoint) and setpoint > 0
    assert result["submit_to_first_setpoint_ms_all"] == [setpoint]


def test_bad_options_get_a_clear_message(capsys):
    assert bench_api.run(_args("--rps", "0")) == 2
    assert "--rps must be positive" in capsys.readouterr().err
    assert bench_api.run(_args("--vehicles", "2", "--submissions", "3")) == 2
    assert "--submissions 3 needs as many vehicles" in capsys.readouterr().err
    assert bench_api.run(_args("--url", "http://127.0.0.1:9", "--token", "")) == 2
    assert "--url needs --token" in capsys.readouterr().err


def test_mission_bodies_are_distinct_vehicles_and_altitudes():
    world = bench_api.DemoWorld.load()
    bodies = [bench_api.mission_body(k, sysid, world) for k, sysid in enumerate((3, 1, 4, 2, 5, 6))]
    assert [b["type"] for b in bodies] == ["water_sampling"] * 4 + ["dust_monitoring"] * 2
    assert [b["vehicles"] for b in bodies] == [[3], [1], [4], [2], [5], [6]]
    transit_alts = [b["altitude_m"] for b in bodies]
    assert len(set(transit_alts)) == len(transit_alts)
    sites = [b["sites"]["features"][0]["properties"]["id"] for b in bodies[:4]]
    assert sites == [9, 10, 11, 12]
    # The survey box stays south of home, away from the obstacles at north 150 and 180 m.
    lat_home = world.home[0]
    for b in bodies[4:]:
        assert all(lat <= lat_home + 1e-9 for _, lat in b["area"]["coordinates"][0])
