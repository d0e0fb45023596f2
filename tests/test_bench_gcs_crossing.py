"""`bench gcs --scene crossing`: the scene's geometry, and a small run over UDP in which the loop's
avoidance must act (two groups through each other, a cylinder field, an ADS-B intruder)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from autopilot_sim.world import World
from bench.gcs_crossing import (
    ALT_M,
    OBSTACLE_MARGIN_M,
    SPACING_M,
    TURN_RAD,
    CrossingScene,
)

pytestmark = pytest.mark.sitl
REPO = Path(__file__).resolve().parent.parent
VEHICLE_RADIUS_M = 0.5  # FormationPlan's default


@pytest.mark.parametrize("n", [2, 5, 6, 8, 20, 50, 100, 250])
def test_scene_slots_are_clear_of_each_other_and_of_the_cylinders_before_and_after_the_turn(n):
    scene = CrossingScene.for_fleet(n)
    c, s = math.cos(TURN_RAD), math.sin(TURN_RAD)
    turned = scene.offsets_m @ np.array([[c, -s], [s, c]]).T
    for slots in (scene.offsets_m, turned):
        d = np.linalg.norm(slots[:, None] - slots[None], axis=2)[~np.eye(n, dtype=bool)]
        assert d.min() >= SPACING_M - 1e-9
        clearance = (np.linalg.norm(slots[:, None] - scene.cylinders[None, :, :2], axis=2) - scene.cylinders[:, 2]
                     - OBSTACLE_MARGIN_M - VEHICLE_RADIUS_M)
        assert clearance.min() > 1.0
    # The two groups swap sides: the northern half ends south of the crossing point and back.
    north = scene.offsets_m[:, 0] > 0
    assert north.sum() == math.ceil(n / 2) and (turned[north, 0] < 0).all() and (turned[~north, 0] > 0).all()
    assert len(scene.cylinders) >= 2


def test_the_intruder_passes_the_crossing_point_when_the_scene_says():
    scene = CrossingScene.for_fleet(8)
    world = World.from_dict(scene.world())
    intruder = world.intruders[0]
    for after in (0.0, 5.0, 31.0, 100.0):
        t = scene.intruder_pass_s(after)
        assert after <= t < after + scene.intruder_period_s + 1e-9
        pos, _ = intruder.state_at(t)
        assert abs(pos[1]) < 1e-6 and pos[2] == pytest.approx(-ALT_M)  # over the crossing point, cluster height
    spawn, _ = world.spawn_positions(8)
    assert np.allclose(spawn[:, :2], scene.offsets_m)


def test_a_small_crossing_binds_the_filter_and_nothing_crashes():
    cmd = [sys.executable, "-m", "api.cli", "bench", "gcs", "--scene", "crossing", "--avoidance", "filter",
           "--vehicles", "6", "--seconds", "12", "--json"]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=85)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])["results"][0]
    for key in ("vehicles", "ticks", "loop_hz", "overruns", "tick_ms_p99", "setpoint_age_ms_p99", "min_separation_m",
                "min_obstacle_clearance_m", "final_formation_error_m", "wall_s", "filter_active_ticks",
                "solves_per_uav_s", "fallbacks", "plan_age_ms_p99", "emulator_crashes"):
        assert key in result, (key, result)
    assert result["vehicles"] == 6 and result["dropped"] == []
    assert result["intruder_tracked"], result
    assert result["filter_active_ticks"] > 0, result  # the avoidance acted at the crossing
    assert result["emulator_crashes"] == 0, result  # the emulator's collision detector stayed silent
    assert result["min_separation_m"] > 0.6, result  # two emulator vehicle radii
