"""PM2.5 survey evaluation (mission.dust_eval), its PNG/GeoJSON output (mission.render), and the paper's
dust case on the emulator's default world."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box, shape

from autopilot_sim.world import World
from gcs.frames import FleetFrame
from mission.dust_eval import METHODS, compare_surveys, cross_validation_rmse, evaluate_survey
from mission.errors import MissionValidationError
from mission.planning import coverage_paths
from mission.render import PNG_SIGNATURE, comparison_png, heatmap_png, survey_geojson

FRAME = FleetFrame(30.2741, 120.1551, 10.0)


def smooth_field(p: np.ndarray) -> np.ndarray:
    return 40.0 + 3.0 * np.sin(p[:, 0] / 50.0) * np.cos(p[:, 1] / 40.0)


def random_readings(n=300, noise=0.2, seed=5, size=200.0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.0, size, (n, 2))
    return pts, smooth_field(pts) + noise * rng.standard_normal(n)


def grid_error(survey) -> float:
    truth = smooth_field(survey.cell_centres()).reshape(survey.grid.shape)
    return float(np.sqrt(np.nanmean((survey.grid - truth) ** 2)))


# -- interpolation and the choice of method -------------------------------------------------------------

def test_a_known_smooth_field_is_recovered_and_the_lowest_cv_error_wins():
    pts, values = random_readings(noise=0.2)
    survey = evaluate_survey(pts, values, box(0, 0, 200, 200), cell_m=10.0)
    assert set(survey.cv_rmse) == set(METHODS)
    assert survey.method == min(survey.cv_rmse, key=survey.cv_rmse.get)
    # CV error cannot beat the sensor noise by much, and the map is far closer to the truth than the noise.
    assert 0.15 < survey.cv_rmse[survey.method] < 0.3
    assert grid_error(survey) < 0.12
    # The choice is right: the chosen method's map error is within 10 % of the best single method's.
    per_method = {m: grid_error(evaluate_survey(pts, values, box(0, 0, 200, 200), 10.0, methods=(m,)))
                  for m in METHODS}
    assert grid_error(survey) <= 1.1 * min(per_method.values())
    assert grid_error(survey) < 0.6 * max(per_method.values())


def test_noise_free_readings_prefer_an_exact_smooth_interpolator_over_idw():
    pts, values = random_readings(noise=0.0)
    survey = evaluate_survey(pts, values, box(0, 0, 200, 200), 10.0, methods=("idw", "linear", "kriging"))
    assert survey.method == "kriging"
    assert survey.cv_rmse["kriging"] < 0.1 * survey.cv_rmse["idw"]
    assert grid_error(survey) < 0.01


def test_cross_validation_uses_held_out_readings():
    # Pure noise has no structure: any interpolator's CV error is at least the noise level.
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 100, (200, 2))
    noise = rng.standard_normal(200)
    for method in ("linear", "idw"):
        assert cross_validation_rmse(method, pts, noise) > 0.9 * noise.std()


def test_cells_outside_the_area_are_nan_and_inside_cells_are_filled():
    area = Polygon([(0, 0), (200, 0), (200, 80), (80, 80), (80, 200), (0, 200)])  # L-shape
    pts, values = random_readings(n=250)
    pts = pts[shapely.contains_xy(area, pts[:, 0], pts[:, 1])]
    values = smooth_field(pts)
    survey = evaluate_survey(pts, values, area, cell_m=10.0, methods=("linear",))
    centres = survey.cell_centres()
    inside = shapely.intersects_xy(area, centres[:, 0], centres[:, 1]).reshape(survey.grid.shape)
    assert np.array_equal(np.isfinite(survey.grid), inside)
    assert inside.sum() == 2 * 200 * 80 / 100 - 80 * 80 / 100  # cell count of the L
    # Cells outside the readings' hull but inside the area got the nearest reading, not NaN.
    hull = shapely.MultiPoint(pts).convex_hull
    outside_hull = inside.ravel() & ~shapely.contains_xy(hull, centres[:, 0], centres[:, 1])
    assert outside_hull.any() and np.all(np.isfinite(survey.grid.ravel()[outside_hull]))


def test_stats_and_json():
    pts, values = random_readings()
    survey = evaluate_survey(pts, values, box(0, 0, 200, 200), 20.0)
    inside = survey.grid[np.isfinite(survey.grid)]
    assert survey.grid_stats["min"] == pytest.approx(inside.min())
    assert survey.grid_stats["mean"] == pytest.approx(inside.mean())
    assert survey.reading_stats["max"] == pytest.approx(values.max())
    assert survey.reading_stats["std"] == pytest.approx(values.std())
    assert survey.sample_count == 300
    d = json.loads(json.dumps(survey.to_dict()))
    assert len(d["grid"]) == len(survey.north_m) and len(d["grid"][0]) == len(survey.east_m)
    assert d["method"] == survey.method and set(d["cv_rmse"]) == set(METHODS)

    area = Polygon([(0, 0), (200, 0), (0, 200)])
    tri = evaluate_survey(pts, values, area, 20.0, methods=("idw",)).to_dict()
    flat = [x for row in tri["grid"] for x in row]
    assert None in flat and any(isinstance(x, float) for x in flat)


def test_repeated_positions_are_averaged_and_counted():
    pts, values = random_readings(n=60)
    twice = evaluate_survey(np.vstack([pts, pts]), np.concatenate([values - 1.0, values + 1.0]),
                            box(0, 0, 200, 200), 20.0, methods=("linear",))
    once = evaluate_survey(pts, values, box(0, 0, 200, 200), 20.0, methods=("linear",))
    assert twice.sample_count == 120
    np.testing.assert_allclose(twice.grid, once.grid, atol=1e-9)


@pytest.mark.parametrize(("args", "message"), [
    ((np.zeros((5, 2)), np.zeros(5)), "10 or more distinct positions, got 1"),
    ((np.zeros((20, 3)), np.zeros(20)), r"\(N, 2\) north/east array"),
    ((np.ones((20, 2)), np.zeros(19)), "got 20 reading positions but values of shape"),
    ((np.column_stack([np.arange(20.0), np.full(20, np.nan)]), np.zeros(20)), "non-finite position or value"),
    ((np.column_stack([np.arange(20.0), np.arange(20.0)]), -np.ones(20)), "cannot be negative"),
])
def test_bad_readings_are_rejected(args, message):
    with pytest.raises(MissionValidationError, match=message):
        evaluate_survey(*args, box(0, 0, 20, 20))


def test_bad_options_are_rejected():
    pts, values = random_readings(n=40)
    with pytest.raises(MissionValidationError, match="unknown interpolation methods"):
        evaluate_survey(pts, values, box(0, 0, 200, 200), methods=("nearest",))
    with pytest.raises(MissionValidationError, match="grid cell must be positive"):
        evaluate_survey(pts, values, box(0, 0, 200, 200), cell_m=0.0)
    with pytest.raises(MissionValidationError, match="cells, above the 250000 limit"):
        evaluate_survey(pts, values, box(0, 0, 2000, 2000), cell_m=1.0)
    with pytest.raises(MissionValidationError, match="collinear"):
        evaluate_survey(np.column_stack([np.arange(20.0), np.arange(20.0)]), np.ones(20), box(0, 0, 20, 20),
                        methods=("linear",))


# -- before / after ------------------------------------------------------------------------------------

def test_comparison_arithmetic_on_the_same_grid():
    pts, values = random_readings()
    area = box(0, 0, 200, 200)
    before = evaluate_survey(pts, values, area, 10.0, methods=("linear",))
    after = evaluate_survey(pts, values - 7.0, area, 10.0, methods=("linear",))
    cmp = compare_surveys(before, after)
    assert not cmp.resampled
    np.testing.assert_allclose(cmp.difference[np.isfinite(cmp.difference)], -7.0, atol=1e-9)
    assert cmp.mean_reduction_ugm3 == pytest.approx(7.0)
    assert cmp.mean_reduction_percent == pytest.approx(700.0 / before.grid_stats["mean"])
    assert cmp.range_before == pytest.approx((before.grid_stats["min"], before.grid_stats["max"]))
    assert cmp.range_after == pytest.approx((before.grid_stats["min"] - 7.0, before.grid_stats["max"] - 7.0))
    d = json.loads(json.dumps(cmp.to_dict()))
    assert d["mean_reduction_ugm3"] == pytest.approx(7.0) and len(d["difference"]) == len(before.north_m)


def test_comparison_resamples_after_onto_befores_grid():
    pts, values = random_readings()
    before = evaluate_survey(pts, values, box(0, 0, 200, 200), 10.0, methods=("linear",))
    after = evaluate_survey(pts, values - 5.0, box(0, 0, 200, 200), 25.0, methods=("linear",))
    cmp = compare_surveys(before, after)
    assert cmp.resampled and cmp.after_grid.shape == before.grid.shape
    assert cmp.mean_reduction_ugm3 == pytest.approx(5.0, abs=1e-9)
    # An after survey of only half the area leaves the other half of the difference unknown.
    half = evaluate_survey(pts, values - 5.0, box(0, 0, 100, 200), 10.0, methods=("linear",))
    cmp_half = compare_surveys(before, half)
    known = np.isfinite(cmp_half.difference)
    assert 0.4 < known.mean() < 0.6 and np.all(before.north_m[known.any(axis=1)] < 100)


@settings(max_examples=15, deadline=None)
@given(shift=st.floats(-20, 20), seed=st.integers(0, 1000))
def test_comparison_reduction_is_the_shift_for_any_shift(shift, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 100, (40, 2))
    values = 50.0 + rng.uniform(0, 5, 40)
    before = evaluate_survey(pts, values, box(0, 0, 100, 100), 20.0, methods=("idw",))
    after = evaluate_survey(pts, values - shift, box(0, 0, 100, 100), 20.0, methods=("idw",))
    assert compare_surveys(before, after).mean_reduction_ugm3 == pytest.approx(shift, abs=1e-9)


# -- output --------------------------------------------------------------------------------------------------

def test_png_and_geojson_outputs():
    pts, values = random_readings(n=120)
    area = box(0, 0, 200, 200)
    before = evaluate_survey(pts, values, area, 20.0, methods=("linear", "idw"))
    after = evaluate_survey(pts, values - 8.0, area, 20.0, methods=("linear", "idw"))
    for png in (heatmap_png(before, "before"), heatmap_png((before.north_m, before.east_m, before.grid), "raw"),
                comparison_png(compare_surveys(before, after))):
        assert png.startswith(PNG_SIGNATURE) and len(png) > 5000

    gj = json.loads(json.dumps(survey_geojson(before, FRAME)))
    assert gj["type"] == "FeatureCollection"
    cells = [f for f in gj["features"] if f["properties"]["kind"] == "cell"]
    samples = [f for f in gj["features"] if f["properties"]["kind"] == "sample"]
    assert len(cells) == np.isfinite(before.grid).sum() and len(samples) == 120
    for f in cells:
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and len(ring) == 5
        poly = shape(f["geometry"])
        assert poly.is_valid and poly.exterior.is_ccw  # RFC 7946 right-hand rule
        lon, lat = poly.centroid.x, poly.centroid.y  # lon/lat order: near the frame origin
        assert abs(lon - FRAME.lon_deg) < 0.01 and abs(lat - FRAME.lat_deg) < 0.01
    # The cell over the origin corner carries the grid value at (north 10, east 10).
    first = min(cells, key=lambda f: (f["properties"]["north_m"], f["properties"]["east_m"]))
    assert first["properties"]["pm25"] == pytest.approx(before.grid[0, 0], abs=1e-3)
    assert shape(first["geometry"]).bounds[1] == pytest.approx(FRAME.lat_deg, abs=1e-7)  # south edge at north 0
    with pytest.raises(MissionValidationError, match="does not match axes"):
        heatmap_png((before.north_m, before.east_m[:-1], before.grid), "bad")


# -- the paper's case on the emulator's default world ----------------------------------------------------------

SURVEY_ALT_M = 20.0
SPEED_MPS, READING_HZ = 8.0, 2.0  # mission default speed, SIM_PM25_RATE default: one reading every 4 m


def fly_survey(world: World, area: Polygon, phase: str, n_uavs: int, spacing_m: float, rng) -> tuple[np.ndarray, ...]:
    """Readings the emulator's sensor would report along the coverage paths (its field model and noise)."""
    step = SPEED_MPS / READING_HZ
    pts = []
    for path in coverage_paths(area, n_uavs, spacing_m, start_ne=(0.0, 0.0)):
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        s = np.arange(0.0, cum[-1], step)
        pts.append(np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])]))
    pts = np.vstack(pts)
    ned = np.column_stack([pts, np.full(len(pts), -SURVEY_ALT_M)])
    values = world.pm25_at(ned, phase) + world.pm25_noise_ugm3 * rng.standard_normal(len(pts))
    return pts, np.maximum(values, 0.0)  # as the emulator reports them


@pytest.mark.parametrize(("north0", "east0"), [(0.0, 0.0), (0.0, 60.0)])
def test_default_world_reproduces_the_papers_dust_ranges(north0, east0):
    # (0, 0): the placement of the issue; (0, 60): the same 200 m x 300 m clear of the 45 m obstacle at
    # north 150, east 40 (the survey flies at 20 m), with the plume still inside.
    world = World.from_file("demo")
    area = box(north0, east0, north0 + 300.0, east0 + 200.0)
    rng = np.random.default_rng(2024)
    surveys = {phase: evaluate_survey(*fly_survey(world, area, phase, 3, 25.0, rng), area, cell_m=10.0)
               for phase in ("before", "after")}
    before, after = surveys["before"], surveys["after"]
    assert before.grid_stats["min"] >= 44.0 and before.grid_stats["max"] <= 50.0
    assert after.grid_stats["min"] >= 33.0 and after.grid_stats["max"] <= 40.0
    # The ranges are the field's, not just inside the bounds: the plume peak is resolved.
    assert before.grid_stats["max"] - before.grid_stats["min"] > 3.0
    assert after.grid_stats["max"] - after.grid_stats["min"] > 3.5
    for survey in (before, after):
        assert survey.cv_rmse[survey.method] < 1.5 * world.pm25_noise_ugm3
    cmp = compare_surveys(before, after)
    assert 9.0 < cmp.mean_reduction_ugm3 < 12.0
