"""A small run of the avoidance benchmark through run(): JSON shape, metric consistency, crash
detection on a deliberately colliding setup, scenario-file round trip."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from bench import bench_avoidance


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict | None, str]:
    parser = argparse.ArgumentParser()
    bench_avoidance.add_arguments(parser)
    code = bench_avoidance.run(parser.parse_args(list(argv)))
    out = capsys.readouterr().out.strip().splitlines()
    try:
        return code, json.loads(out[-1]), out[-1]
    except (json.JSONDecodeError, IndexError):
        return code, None, "\n".join(out)


def test_small_campaign_all_methods_and_scenario_round_trip(tmp_path: Path, capsys) -> None:
    scen = tmp_path / "scenes.json"
    code, rep, _ = _run(capsys, "--scenes", "2", "--rounds", "2", "--seed", "3", "--time-limit", "5", "--workers", "1",
                        "--json", "--write-scenario-file", str(scen))
    assert code == 0 and rep is not None
    assert rep["scenes"] == 2 and rep["rounds"] == 4 and rep["wall_s"] > 0
    assert set(rep["methods"]) == set(bench_avoidance.METHODS)
    for name, m in rep["methods"].items():
        for key in ("csr", "ccr", "timeout_rate", "mean_time_s", "min_separation_m", "solves_per_uav_s", "wall_s"):
            assert key in m, (name, key)
        assert m["csr"] + m["ccr"] + m["timeout_rate"] == pytest.approx(1.0, abs=1e-3)
        assert isinstance(m["min_separation_m"], float) and m["min_separation_m"] < 50.0  # measured, not inf
        assert len(m["per_scene_csr"]) == len(m["per_scene_ccr"]) == 2
    assert rep["methods"]["none"]["solves_per_uav_s"] == 0.0
    assert rep["methods"]["dcbf_mpc_time"]["solves_per_uav_s"] >= 4.9  # every UAV every 0.2 s step
    assert rep["methods"]["dcbf_mpc_event"]["solves_per_uav_s"] < rep["methods"]["dcbf_mpc_time"]["solves_per_uav_s"]
    # The written file reproduces the run.
    data = json.loads(scen.read_text())
    assert set(data) == {"arena", "uav", "dt_s", "time_limit_s", "scenes"}
    assert set(data["scenes"][0]) == {"static", "moving", "starts", "goals", "rounds"}
    code, again, _ = _run(capsys, "--scenario-file", str(scen), "--methods", "none,apf", "--workers", "1", "--json")
    assert code == 0 and again is not None
    for name in ("none", "apf"):
        for key in ("csr", "ccr", "min_separation_m", "per_scene_csr"):
            assert again["methods"][name][key] == rep["methods"][name][key]


def _one_scene(static: list[dict], time_limit: float = 12.0, moving: list[dict] | None = None) -> dict:
    return {"arena": {"x_min": -30, "x_max": 30, "y_min": -20, "y_max": 20, "altitude_m": 10},
            "uav": {"radius_m": 0.4, "v_max_mps": 5.0, "a_max_mps2": 3.0}, "dt_s": 0.2, "time_limit_s": time_limit,
            "scenes": [{"static": static, "moving": moving or [], "starts": [[-20.0, -8.0], [-20.0, 0.0], [-20.0, 8.0],
                                                                  [-20.0, 16.0], [-20.0, -16.0]],
                        "goals": [[20.0, -8.0], [20.0, 0.0], [20.0, 8.0], [20.0, 16.0], [20.0, -16.0]],
                        "rounds": {"count": 2, "seed": 1}}]}


def test_head_on_moving_obstacle_is_a_crash_and_open_sky_a_success(tmp_path: Path, capsys) -> None:
    # `none` follows the static map's guide, so a cylinder is flown around; a moving obstacle is not.
    blocked = tmp_path / "blocked.json"
    blocked.write_text(json.dumps(_one_scene([{"x": 0.0, "y": 0.0, "r": 2.0}],
                                             moving=[{"x": -12.0, "y": 8.0, "vx": -2.0, "vy": 0.0, "r": 2.0}])))
    code, rep, _ = _run(capsys, "--scenario-file", str(blocked), "--methods", "none", "--workers", "1", "--json")
    assert code == 0 and rep is not None
    assert rep["methods"]["none"]["ccr"] == 1.0 and rep["methods"]["none"]["min_separation_m"] < 0.0
    free = tmp_path / "free.json"
    free.write_text(json.dumps(_one_scene([], time_limit=16.0)))
    code, rep, _ = _run(capsys, "--scenario-file", str(free), "--methods", "none", "--workers", "1", "--json")
    assert code == 0 and rep is not None
    m = rep["methods"]["none"]
    # 40 m at <= 5 m/s; the plant is PX4 SIH's airframe, whose 1 N/(m/s) of drag the velocity loop
    # only overcomes through its slow integrator (MPC_XY_VEL_I_ACC 0.4), as PX4's: ~4 m/s flown.
    assert m["csr"] == 1.0 and m["ccr"] == 0.0 and 8.0 < m["mean_time_s"] < 14.0


def test_bad_input_is_refused_with_a_message(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**_one_scene([]), "uav": {"radius_m": 0.4, "v_max_mps": -1, "a_max_mps2": 3}}))
    code, _, text = _run(capsys, "--scenario-file", str(bad), "--json")
    assert code == 2 and "v_max_mps" in text
    code, _, text = _run(capsys, "--methods", "teleport", "--json")
    assert code == 2 and "teleport" in text
    with pytest.raises(bench_avoidance.ScenarioError, match="starts and goals"):
        bench_avoidance.campaign_from_json({**_one_scene([]), "scenes": [{"starts": [[0, 0]], "goals": [],
                                                                          "rounds": {"count": 1, "seed": 0}}]})


def test_the_guide_leads_a_uav_outside_the_arena_back_in() -> None:
    import numpy as np

    from bench.avoidance_methods import GuideField
    from bench.avoidance_scenes import ARENA

    goal = np.array([[25.0, 0.0]])
    guide = GuideField(np.zeros((0, 3)), goal, ARENA, 0.4)
    # 7 m beyond the y = 20 wall, level with the goal: the way is straight back (-y); a field clipped
    # at the wall is flat out there and sent the UAV on along +y, away for good.
    dist, unit = guide.query(np.array([[25.0, 27.0], [-40.0, 0.0]]), np.array([0, 0]))
    np.testing.assert_allclose(unit[0], [0.0, -1.0], atol=0.2)
    np.testing.assert_allclose(unit[1], [1.0, 0.0], atol=0.2)
    np.testing.assert_allclose(dist, [27.0, 65.0], atol=1.0)
