"""Patrol evaluation (mission.patrol_eval) and track output (mission.render)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import box, shape

from gcs.frames import FleetFrame
from mission.errors import MissionValidationError
from mission.patrol_eval import evaluate_patrol
from mission.planning import coverage_paths, path_length
from mission.render import PNG_SIGNATURE, patrol_png, tracks_geojson

FRAME = FleetFrame(30.2741, 120.1551, 10.0)


def timed(path_ne: np.ndarray, speed: float, down: float = -20.0, t0: float = 0.0) -> np.ndarray:
    """A (T, 4) track flying path_ne at constant speed."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_ne, axis=0), axis=1))])
    return np.column_stack([t0 + cum / speed, path_ne, np.full(len(path_ne), down)])


def test_lawnmower_tracks_cover_the_area():
    area = box(0, 0, 300, 200)
    paths = coverage_paths(area, 3, 20.0)
    tracks = {k + 1: timed(p, 8.0, -20.0 - 4 * k) for k, p in enumerate(paths)}
    result = evaluate_patrol(tracks, area, sensor_radius_m=10.5, cell_m=5.0)
    assert result.coverage_percent == pytest.approx(100.0)
    assert result.cell_count == 60 * 40
    for k, p in enumerate(paths):
        assert result.distance_m[k + 1] == pytest.approx(path_length(p))
        assert result.duration_s[k + 1] == pytest.approx(path_length(p) / 8.0)
    # Only the top strip (north 200-300): a third of the area plus at most the 10.5 m the sensor sees past it.
    top = evaluate_patrol({3: tracks[3]}, area, sensor_radius_m=10.5, cell_m=5.0)
    assert 100.0 / 3 < top.coverage_percent < 100.0 * 110.5 / 300
    # A sensor too small for the line spacing leaves stripes unseen.
    narrow = evaluate_patrol(tracks, area, sensor_radius_m=5.0, cell_m=5.0)
    assert 40.0 < narrow.coverage_percent < 70.0


def test_sparse_samples_of_a_fast_uav_do_not_skip_cells():
    area = box(0, 0, 10, 400)
    track = np.array([[0.0, 5.0, 0.0, -20.0], [10.0, 5.0, 400.0, -20.0]])  # 40 m/s, two samples only
    assert evaluate_patrol({1: track}, area, sensor_radius_m=6.0, cell_m=2.0).coverage_percent == pytest.approx(100)


def test_revisit_gaps_of_two_passes():
    # A 2 m x 2 m area (4 cells of 1 m) passed twice: out along east at 10 m/s, back 10 s later.
    area = box(-1, -1, 1, 1)
    track = np.array([[0.0, 0.0, -50.0, -20.0], [10.0, 0.0, 50.0, -20.0], [20.0, 0.0, -50.0, -20.0]])
    radius = 5.0
    result = evaluate_patrol({1: track}, area, sensor_radius_m=radius, cell_m=1.0)
    assert result.coverage_percent == 100.0 and result.revisited_fraction == 1.0
    # Cell centres at north +-0.5, east +-0.5: seen while |east - e_c| <= sqrt(r^2 - 0.25).
    half = math.sqrt(radius**2 - 0.25) / 10.0  # seconds on either side of the pass over the centre
    gaps = []
    for e_c in (-0.5, 0.5):
        first_pass, second_pass = (e_c + 50.0) / 10.0, 10.0 + (50.0 - e_c) / 10.0
        gaps.append((second_pass - half) - (first_pass + half))
    assert result.revisit_mean_s == pytest.approx(np.mean(gaps), abs=0.1)
    assert result.revisit_max_s == pytest.approx(max(gaps), abs=0.1)
    once = evaluate_patrol({1: track[:2]}, area, sensor_radius_m=radius, cell_m=1.0)
    assert once.revisited_fraction == 0.0 and once.revisit_mean_s is None


def test_minimum_separation_is_exact_between_samples():
    # UAV 1 samples every 0.7 s, UAV 2 only at its ends; the closest approach (t = 5 s) falls between
    # UAV 1's samples: relative position (20 t - 100, -4, 0) -> 4 m at t = 5.
    t1 = np.arange(0.0, 10.01, 0.7)
    uav1 = np.column_stack([t1, 10 * t1, np.zeros_like(t1), np.full_like(t1, -20.0)])
    uav2 = np.array([[0.0, 100.0, 4.0, -20.0], [10.0, 0.0, 4.0, -20.0]])
    uav3 = np.array([[0.0, 0.0, 500.0, -30.0], [10.0, 0.0, 500.0, -30.0]])
    result = evaluate_patrol({1: uav1, 2: uav2, 3: uav3}, None, sensor_radius_m=10.0)
    assert result.min_separation_m == pytest.approx(4.0, abs=1e-9)
    assert result.min_separation_pair == (1, 2)
    assert result.min_separation_time_s == pytest.approx(5.0, abs=1e-9)
    assert result.pair_min_separation_m[(1, 3)] == pytest.approx(math.hypot(500.0, 10.0))
    assert result.coverage_percent is None


def test_altitude_layers_count_in_separation_and_disjoint_times_do_not():
    a = np.array([[0.0, 0.0, 0.0, -20.0], [10.0, 100.0, 0.0, -20.0]])
    b = np.array([[0.0, 100.0, 0.0, -24.0], [10.0, 0.0, 0.0, -24.0]])
    assert evaluate_patrol({1: a, 2: b}, None, 10.0).min_separation_m == pytest.approx(4.0)
    later = b.copy()
    later[:, 0] += 20.0  # flies after UAV 1 has landed
    result = evaluate_patrol({1: a, 2: later}, None, 10.0)
    assert result.min_separation_m is None and result.pair_min_separation_m == {}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000))
def test_exact_separation_matches_dense_sampling(seed):
    rng = np.random.default_rng(seed)

    def random_track():
        t = np.sort(np.concatenate([[0.0, 20.0], rng.uniform(0, 20, int(rng.integers(0, 6)))]))
        return np.column_stack([t, rng.uniform(-50, 50, (len(t), 2)), rng.uniform(-30, -10, len(t))])

    a, b = random_track(), random_track()
    exact = evaluate_patrol({1: a, 2: b}, None, 10.0).min_separation_m
    dense = np.linspace(0, 20, 20001)
    pa = np.column_stack([np.interp(dense, a[:, 0], a[:, k]) for k in (1, 2, 3)])
    pb = np.column_stack([np.interp(dense, b[:, 0], b[:, k]) for k in (1, 2, 3)])
    sampled = float(np.linalg.norm(pa - pb, axis=1).min())
    assert exact <= sampled + 1e-9

    def top_speed(track):
        return float(np.max(np.linalg.norm(np.diff(track[:, 1:], axis=0), axis=1) / np.diff(track[:, 0])))

    # The true closest approach lies within one sampling step of a sample, and the separation
    # changes at most at the sum of the two top speeds (random points close in time are fast).
    step = dense[1] - dense[0]
    assert sampled - exact <= (top_speed(a) + top_speed(b)) * step + 1e-9


def test_intruder_encounters_and_closest_approach():
    # The UAV hovers at the origin; the intruder passes it at 10 m, turns, and passes at 20 m.
    uav = np.array([[0.0, 0.0, 0.0, -20.0], [100.0, 0.0, 0.0, -20.0]])
    intruder = np.array([[0.0, -100.0, 10.0, -20.0], [20.0, 100.0, 10.0, -20.0], [30.0, 100.0, 20.0, -20.0],
                         [50.0, -100.0, 20.0, -20.0]])
    result = evaluate_patrol({1: uav}, None, 10.0, intruder_tracks={7: intruder}, encounter_radius_m=30.0)
    (report,) = result.intruders
    assert report.intruder_id == 7 and report.closest_uav == 1
    assert report.closest_approach_m == pytest.approx(10.0) and report.closest_time_s == pytest.approx(10.0)
    assert report.encounter_count == 2 and result.encounter_count == 2
    first, second = report.encounters
    half = math.sqrt(30.0**2 - 10.0**2) / 10.0  # 10 m/s along north
    assert (first["start_s"], first["end_s"]) == pytest.approx((10.0 - half, 10.0 + half))
    half2 = math.sqrt(30.0**2 - 20.0**2) / 10.0
    assert (second["start_s"], second["end_s"]) == pytest.approx((40.0 - half2, 40.0 + half2))
    # Two UAVs of a formation meeting it together make one encounter.
    wingman = uav.copy()
    wingman[:, 2] = 4.0
    both = evaluate_patrol({1: uav, 2: wingman}, None, 10.0, intruder_tracks={7: intruder})
    assert both.intruders[0].encounter_count == 2 and len(both.intruders[0].encounters) == 4
    assert both.intruders[0].closest_uav == 2 and both.intruders[0].closest_approach_m == pytest.approx(6.0)
    far = evaluate_patrol({1: uav}, None, 10.0, intruder_tracks={7: intruder}, encounter_radius_m=5.0)
    assert far.encounter_count == 0


def test_to_dict_is_json():
    area = box(0, 0, 100, 100)
    tracks = {k + 1: timed(p, 5.0) for k, p in enumerate(coverage_paths(area, 2, 20.0))}
    intruder = np.array([[0.0, 50.0, -50.0, -40.0], [20.0, 50.0, 150.0, -40.0]])
    d = json.loads(json.dumps(evaluate_patrol(tracks, area, 12.0, {1: intruder}).to_dict()))
    assert d["coverage_percent"] == 100.0 and d["min_separation_pair"] == [1, 2]
    assert set(d["distance_m"]) == {"1", "2"} and d["intruders"][0]["intruder_id"] == 1


@pytest.mark.parametrize(("tracks", "kwargs", "message"), [
    ({}, {}, "no tracks"),
    ({1: np.zeros((3, 3))}, {}, r"non-empty \(T, 4\) array"),
    ({1: np.array([[1.0, 0, 0, 0], [0.0, 1, 1, 0]])}, {}, "times must not decrease"),
    ({1: np.array([[0.0, np.nan, 0, 0]])}, {}, "non-finite"),
    ({1: np.zeros((2, 4))}, {"sensor_radius_m": 0.0}, "sensor radius must be positive"),
    ({1: np.zeros((2, 4))}, {"intruder_tracks": {5: np.zeros((2, 2))}}, "intruder track of 5"),
])
def test_bad_tracks_are_rejected(tracks, kwargs, message):
    args = {"sensor_radius_m": 10.0} | kwargs
    with pytest.raises(MissionValidationError, match=message):
        evaluate_patrol(tracks, box(0, 0, 10, 10), **args)


def test_track_outputs():
    area = box(0, 0, 100, 100)
    tracks = {k + 1: timed(p, 5.0, -20.0 - 4 * k) for k, p in enumerate(coverage_paths(area, 2, 20.0))}
    tracks[9] = np.array([[0.0, 5.0, 5.0, -10.0]])  # a single sample
    png = patrol_png(tracks, area, {1: np.array([[0.0, 50.0, -50.0, -40.0], [20.0, 50.0, 150.0, -40.0]])})
    assert png.startswith(PNG_SIGNATURE) and len(png) > 5000
    gj = json.loads(json.dumps(tracks_geojson(tracks, FRAME)))
    kinds = {f["properties"]["uav"]: f["geometry"]["type"] for f in gj["features"]}
    assert kinds == {1: "LineString", 2: "LineString", 9: "Point"}
    line = gj["features"][0]["geometry"]["coordinates"]
    assert len(line) == len(tracks[1])
    lon, lat, alt = line[0]
    assert abs(lon - FRAME.lon_deg) < 0.01 and abs(lat - FRAME.lat_deg) < 0.01  # lon first
    assert alt == pytest.approx(FRAME.alt_m + 20.0, abs=0.01)
    assert shape(gj["features"][0]["geometry"]).is_valid
