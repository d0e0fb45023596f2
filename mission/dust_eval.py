"""PM2.5 survey evaluation: readings at positions -> a grid over the area, the interpolator chosen by measured error.

Pure numerics (arrays in, dataclasses out); coordinates are (north, east) metres (see `mission.geo`).

Candidates (all fitted on the readings themselves):
- `linear`: piecewise-linear on the Delaunay triangulation (scipy `griddata`); exact at the readings.
- `cubic`: Clough-Tocher C1 cubic (scipy `griddata`); exact at the readings.
- `rbf_tps`: thin-plate spline (scipy `RBFInterpolator`) with a smoothing term, the smoothing picked
  from a small ladder by the same cross-validation; it averages sensor noise away.
- `idw`: inverse-distance weighting (power 2) over the 8 nearest readings.
- `kriging`: ordinary kriging over the 24 nearest readings with a variogram fitted to the empirical
  semivariogram (exponential, Gaussian or spherical model, nugget included); the nugget is treated as
  measurement noise, so the map estimates the noise-free field instead of reproducing each reading.
Cells of `linear`/`cubic` outside the readings' convex hull take the nearest reading.

Choice: k-fold cross-validation (readings split into `folds` random folds with a fixed seed, each fold
predicted from the others); the lowest RMSE wins and every candidate's RMSE is reported. The rbf
smoothing and the variogram are tuned on all readings, so their CV RMSE is slightly optimistic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.interpolate import RBFInterpolator, RegularGridInterpolator, griddata
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from .errors import MissionValidationError

METHODS = ("linear", "cubic", "rbf_tps", "idw", "kriging")
DEFAULT_METHODS = METHODS
MAX_GRID_CELLS = 250_000
MIN_READINGS = 10
_RBF_SMOOTHING = (0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # on coordinates scaled to the unit square
_IDW_NEIGHBOURS = 8
_KRIGING_NEIGHBOURS = 24
_VARIOGRAM_MAX_POINTS = 1500


# -- interpolators ----------------------------------------------------------------------------------

def _fill_nearest(points: np.ndarray, values: np.ndarray, query: np.ndarray, est: np.ndarray) -> np.ndarray:
    missing = ~np.isfinite(est)
    if missing.any():
        _, idx = cKDTree(points).query(query[missing])
        est = est.copy()
        est[missing] = values[idx]
    return est


def _predict_griddata(kind: str, points, values, query, _params):
    try:
        est = griddata(points, values, query, method=kind)
    except Exception as exc:  # qhull refuses collinear or too few points  # noqa: BLE001
        raise MissionValidationError(f"{kind} interpolation impossible: readings are collinear or too few") from exc
    return _fill_nearest(points, values, query, est)


def _predict_idw(points, values, query, _params):
    k = min(_IDW_NEIGHBOURS, len(points))
    dist, idx = cKDTree(points).query(query, k=k)
    dist, idx = dist.reshape(len(query), k), idx.reshape(len(query), k)
    weight = 1.0 / np.maximum(dist, 1e-9) ** 2
    exact = dist[:, 0] < 1e-9  # a query on a reading takes that reading
    est = (weight * values[idx]).sum(axis=1) / weight.sum(axis=1)
    est[exact] = values[idx[exact, 0]]
    return est


class _Scaler:
    """Coordinates to roughly the unit square, so smoothing and conditioning do not depend on metres."""

    def __init__(self, points: np.ndarray):
        self.origin = points.min(axis=0)
        self.scale = max(float(np.ptp(points, axis=0).max()), 1e-9)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return (p - self.origin) / self.scale


def _predict_rbf(points, values, query, params):
    scaler = _Scaler(points)
    rbf = RBFInterpolator(scaler(points), values, kernel="thin_plate_spline",
                          smoothing=float(params.get("smoothing", 0.0)),
                          neighbors=None if len(points) <= 1200 else 200)
    return rbf(scaler(query))


_VARIOGRAM_MODELS = {
    # correlation rho(h / range) of the noise-free field
    "exponential": lambda r: np.exp(-3.0 * r),
    "gaussian": lambda r: np.exp(-3.0 * r * r),
    "spherical": lambda r: np.where(r < 1.0, 1.0 - 1.5 * r + 0.5 * r**3, 0.0),
}


def fit_variogram(points: np.ndarray, values: np.ndarray) -> dict[str, float | str]:
    """Weighted least-squares fit of nugget + partial sill * (1 - rho(h/range)) to the empirical
    semivariogram (20 lag bins up to half the largest distance); the best of _VARIOGRAM_MODELS."""
    if len(points) > _VARIOGRAM_MAX_POINTS:  # deterministic thinning keeps the pair count bounded
        take = np.linspace(0, len(points) - 1, _VARIOGRAM_MAX_POINTS).astype(int)
        points, values = points[take], values[take]
    i, j = np.triu_indices(len(points), k=1)
    h = np.linalg.norm(points[i] - points[j], axis=1)
    half_var = 0.5 * (values[i] - values[j]) ** 2
    h_max = 0.5 * float(h.max())
    edges = np.linspace(0.0, h_max, 21)
    which = np.digitize(h, edges) - 1
    ok = (which >= 0) & (which < 20)
    counts = np.bincount(which[ok], minlength=20)
    sums = np.bincount(which[ok], weights=half_var[ok], minlength=20)
    centres = np.bincount(which[ok], weights=h[ok], minlength=20)
    used = counts > 0
    lag, gamma, weight = centres[used] / counts[used], sums[used] / counts[used], np.sqrt(counts[used])
    total_var = max(float(np.var(values)), 1e-12)
    best: dict[str, float | str] | None = None
    for name, rho in _VARIOGRAM_MODELS.items():
        # Cressie's weights (pair count / model^2): short lags, which fix the nugget, count fully.
        def residual(x, rho=rho):
            nugget, psill, rng = x
            model = nugget + psill * (1.0 - rho(lag / rng))
            return weight * (gamma / np.maximum(model, 1e-12 * total_var) - 1.0)

        x0 = [0.1 * total_var, total_var, 0.5 * h_max]
        lower = [1e-6 * total_var, 1e-6 * total_var, 1e-3 * h_max]
        upper = [2.0 * total_var, 10.0 * total_var, 10.0 * h_max]
        fit = least_squares(residual, x0, bounds=(lower, upper))
        cost = float(fit.cost)
        if best is None or cost < best["cost"]:
            best = {"model": name, "nugget": float(fit.x[0]), "psill": float(fit.x[1]),
                    "range_m": float(fit.x[2]), "cost": cost}
    return best


def _predict_kriging(points, values, query, params):
    rho = _VARIOGRAM_MODELS[params["model"]]
    nugget, psill, rng = float(params["nugget"]), float(params["psill"]), float(params["range_m"])
    k = min(_KRIGING_NEIGHBOURS, len(points))
    _, idx = cKDTree(points).query(query, k=k)
    idx = idx.reshape(len(query), k)
    near = points[idx]  # (Q, k, 2)
    d_data = np.linalg.norm(near[:, :, None, :] - near[:, None, :, :], axis=-1)
    d_query = np.linalg.norm(near - query[:, None, :], axis=-1)
    # Covariance form of ordinary kriging; the nugget (sensor noise) only on the diagonal, so the
    # estimate is of the noise-free field. The last row/column is the unbiasedness constraint.
    lhs = np.ones((len(query), k + 1, k + 1))
    lhs[:, :k, :k] = psill * rho(d_data / rng) + (nugget + 1e-10 * psill) * np.eye(k)
    lhs[:, k, k] = 0.0
    rhs = np.ones((len(query), k + 1))
    rhs[:, :k] = psill * rho(d_query / rng)
    weights = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    return (weights[:, :k] * values[idx]).sum(axis=1)


def _predictor(method: str):
    return {
        "linear": lambda p, v, q, params: _predict_griddata("linear", p, v, q, params),
        "cubic": lambda p, v, q, params: _predict_griddata("cubic", p, v, q, params),
        "rbf_tps": _predict_rbf,
        "idw": _predict_idw,
        "kriging": _predict_kriging,
    }[method]


def predict(method: str, points: np.ndarray, values: np.ndarray, query: np.ndarray,
            params: dict | None = None) -> np.ndarray:
    """Fit `method` (with its tuned params, e.g. a DustSurvey's method_params) and evaluate at query (Q, 2)."""
    if method not in METHODS:
        raise MissionValidationError(f"unknown interpolation method {method!r}; use one of {', '.join(METHODS)}")
    return _predictor(method)(np.asarray(points, float), np.asarray(values, float),
                              np.asarray(query, float).reshape(-1, 2), params or {})


def _folds(n: int, folds: int, seed: int) -> list[np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    return [order[k::folds] for k in range(folds)]


def cross_validation_rmse(method: str, points: np.ndarray, values: np.ndarray, params: dict | None = None,
                          folds: int = 5, seed: int = 0) -> float:
    """RMSE of predicting each fold of readings from the other folds."""
    errors = np.empty(len(values))
    for held in _folds(len(values), folds, seed):
        train = np.setdiff1d(np.arange(len(values)), held)
        errors[held] = predict(method, points[train], values[train], points[held], params) - values[held]
    return float(np.sqrt(np.mean(errors**2)))


def _tune(method: str, points: np.ndarray, values: np.ndarray, folds: int, seed: int) -> tuple[dict, float]:
    """The method's parameters (tuned where it has any) and its CV RMSE."""
    if method == "rbf_tps":
        scored = [(cross_validation_rmse(method, points, values, {"smoothing": s}, folds, seed), s)
                  for s in _RBF_SMOOTHING]
        rmse, smoothing = min(scored)
        return {"smoothing": smoothing}, rmse
    params = fit_variogram(points, values) if method == "kriging" else {}
    return params, cross_validation_rmse(method, points, values, params, folds, seed)


# -- results ----------------------------------------------------------------------------------------

def _stats(v: np.ndarray) -> dict[str, float]:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"min": math.nan, "max": math.nan, "mean": math.nan, "std": math.nan}
    return {"min": float(v.min()), "max": float(v.max()), "mean": float(v.mean()), "std": float(v.std())}


def _json_number(x: float, digits: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


def _json_grid(grid: np.ndarray, digits: int = 3) -> list[list[float | None]]:
    return [[_json_number(x, digits) for x in row] for row in grid]


@dataclass
class DustSurvey:
    """A PM2.5 map: grid[i, j] is the estimate at (north_m[i], east_m[j]) (cell centres), NaN outside the area."""

    north_m: np.ndarray  # (R,) cell-centre axis
    east_m: np.ndarray  # (C,)
    grid: np.ndarray  # (R, C) ug/m3
    cell_m: float
    method: str
    method_params: dict
    cv_rmse: dict[str, float]  # per candidate method, ug/m3
    grid_stats: dict[str, float]  # min/max/mean/std over in-area cells
    reading_stats: dict[str, float]  # the same over the raw readings
    sample_count: int
    points_ne: np.ndarray = field(repr=False)  # (N, 2) the readings' positions
    values: np.ndarray = field(repr=False)  # (N,)

    @property
    def in_area(self) -> np.ndarray:
        return np.isfinite(self.grid)

    def cell_centres(self) -> np.ndarray:
        """(R*C, 2) north/east of every cell centre, row-major like grid.ravel()."""
        nn, ee = np.meshgrid(self.north_m, self.east_m, indexing="ij")
        return np.column_stack([nn.ravel(), ee.ravel()])

    def to_dict(self) -> dict:
        return {
            "north_m": [round(float(x), 3) for x in self.north_m],
            "east_m": [round(float(x), 3) for x in self.east_m],
            "cell_m": float(self.cell_m),
            "grid": _json_grid(self.grid),
            "method": self.method,
            "method_params": {k: (v if isinstance(v, str) else _json_number(v, 6))
                              for k, v in self.method_params.items()},
            "cv_rmse": {k: _json_number(v, 4) for k, v in self.cv_rmse.items()},
            "grid_stats": {k: _json_number(v) for k, v in self.grid_stats.items()},
            "reading_stats": {k: _json_number(v) for k, v in self.reading_stats.items()},
            "sample_count": int(self.sample_count),
            "units": "ug/m3",
        }


def _grid_axes(area: Polygon, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    n0, e0, n1, e1 = area.bounds
    rows, cols = max(1, math.ceil((n1 - n0) / cell_m)), max(1, math.ceil((e1 - e0) / cell_m))
    if rows * cols > MAX_GRID_CELLS:
        raise MissionValidationError(f"a {cell_m} m grid over the area has {rows * cols} cells, above the "
                                     f"{MAX_GRID_CELLS} limit; use a larger cell")
    # Centre the grid on the area's bounds so the margins on both sides are equal.
    north = n0 + 0.5 * (n1 - n0 - rows * cell_m) + (np.arange(rows) + 0.5) * cell_m
    east = e0 + 0.5 * (e1 - e0 - cols * cell_m) + (np.arange(cols) + 0.5) * cell_m
    return north, east


def _check_readings(points_ne, values) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points_ne, dtype=float)
    vals = np.asarray(values, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise MissionValidationError(f"reading positions must be an (N, 2) north/east array, got shape {pts.shape}")
    if vals.shape != (len(pts),):
        raise MissionValidationError(f"got {len(pts)} reading positions but values of shape {vals.shape}")
    bad = ~(np.isfinite(pts).all(axis=1) & np.isfinite(vals))
    if bad.any():
        raise MissionValidationError(f"{int(bad.sum())} readings have a non-finite position or value "
                                     f"(first: index {int(np.argmax(bad))})")
    if np.any(vals < 0):
        raise MissionValidationError(f"PM2.5 cannot be negative (reading {int(np.argmin(vals))}: {vals.min()})")
    distinct = len(np.unique(np.round(pts, 6), axis=0))
    if distinct < MIN_READINGS:
        raise MissionValidationError(f"a survey needs readings at {MIN_READINGS} or more distinct positions, "
                                     f"got {distinct}")
    return pts, vals


def _merge_duplicates(pts: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Readings at the same position (a hovering UAV) averaged into one: interpolators need distinct sites."""
    key, inverse = np.unique(np.round(pts, 6), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    counts = np.bincount(inverse)
    return key, np.bincount(inverse, weights=vals) / counts


def evaluate_survey(points_ne: np.ndarray, values: np.ndarray, area_ne: Polygon, cell_m: float = 10.0,
                    methods: Sequence[str] = DEFAULT_METHODS, folds: int = 5, seed: int = 0) -> DustSurvey:
    """Map PM2.5 readings (ug/m3) at points_ne to a cell_m grid over area_ne with the candidate of lowest CV RMSE."""
    pts, vals = _check_readings(points_ne, values)
    if not isinstance(area_ne, Polygon) or area_ne.is_empty or area_ne.area <= 0:
        raise MissionValidationError("the survey area must be a non-empty Polygon")
    if not math.isfinite(cell_m) or cell_m <= 0:
        raise MissionValidationError(f"grid cell must be positive, got {cell_m} m")
    methods = tuple(methods)
    if not methods:
        raise MissionValidationError("give at least one interpolation method")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise MissionValidationError(f"unknown interpolation methods {unknown}; use any of {', '.join(METHODS)}")
    if int(folds) != folds or folds < 2:
        raise MissionValidationError(f"cross-validation needs at least 2 folds, got {folds}")
    raw_stats, sample_count = _stats(vals), len(vals)
    pts, vals = _merge_duplicates(pts, vals)
    if len(vals) < folds * 3:
        raise MissionValidationError(f"{len(vals)} distinct readings are too few for {folds}-fold cross-validation")

    north, east = _grid_axes(area_ne, cell_m)  # before the fitting: a refused grid costs nothing
    tuned = {m: _tune(m, pts, vals, int(folds), seed) for m in methods}
    cv = {m: rmse for m, (_, rmse) in tuned.items()}
    best = min(methods, key=lambda m: (cv[m], methods.index(m)))

    nn, ee = np.meshgrid(north, east, indexing="ij")
    inside = shapely.intersects_xy(area_ne, nn, ee)  # interior or boundary
    grid = np.full(nn.shape, np.nan)
    if inside.any():
        grid[inside] = predict(best, pts, vals, np.column_stack([nn[inside], ee[inside]]), tuned[best][0])
    return DustSurvey(north, east, grid, float(cell_m), best, dict(tuned[best][0]), cv, _stats(grid),
                      raw_stats, sample_count, pts, vals)


# -- before / after ------------------------------------------------------------------------------------

@dataclass
class DustComparison:
    """after - before on before's grid (negative = PM2.5 fell); reduction = before - after (positive = cleaner)."""

    before: DustSurvey
    after_grid: np.ndarray  # after on before's grid
    difference: np.ndarray  # after - before, NaN where either is NaN
    mean_before_ugm3: float
    mean_after_ugm3: float
    mean_reduction_ugm3: float
    mean_reduction_percent: float
    range_before: tuple[float, float]
    range_after: tuple[float, float]
    resampled: bool  # True when after was re-evaluated onto before's grid

    @property
    def north_m(self) -> np.ndarray:
        return self.before.north_m

    @property
    def east_m(self) -> np.ndarray:
        return self.before.east_m

    def to_dict(self) -> dict:
        return {
            "north_m": [round(float(x), 3) for x in self.north_m],
            "east_m": [round(float(x), 3) for x in self.east_m],
            "cell_m": self.before.cell_m,
            "difference": _json_grid(self.difference),
            "after_on_before_grid": _json_grid(self.after_grid),
            "mean_before_ugm3": _json_number(self.mean_before_ugm3),
            "mean_after_ugm3": _json_number(self.mean_after_ugm3),
            "mean_reduction_ugm3": _json_number(self.mean_reduction_ugm3),
            "mean_reduction_percent": _json_number(self.mean_reduction_percent, 2),
            "range_before": [_json_number(x) for x in self.range_before],
            "range_after": [_json_number(x) for x in self.range_after],
            "resampled": self.resampled,
            "units": "ug/m3",
        }


def _same_grid(a: DustSurvey, b: DustSurvey) -> bool:
    return (a.grid.shape == b.grid.shape and np.allclose(a.north_m, b.north_m, atol=1e-6)
            and np.allclose(a.east_m, b.east_m, atol=1e-6))


def compare_surveys(before: DustSurvey, after: DustSurvey) -> DustComparison:
    """Before/after comparison on before's grid. If the grids differ, after's readings are re-evaluated
    with after's chosen method onto before's cells (better than resampling after's grid)."""
    if _same_grid(before, after):
        after_grid, resampled = after.grid.copy(), False
    else:
        after_grid = np.full(before.grid.shape, np.nan)
        cells = before.cell_centres()[before.in_area.ravel()]
        after_grid[before.in_area] = predict(after.method, after.points_ne, after.values, cells, after.method_params)
        # Cells of before's grid that after's survey did not cover (outside its grid's extent) are unknown.
        interp = RegularGridInterpolator((after.north_m, after.east_m), after.in_area.astype(float),
                                         method="nearest", bounds_error=False, fill_value=0.0)
        covered = np.zeros(before.grid.shape, dtype=bool)
        covered[before.in_area] = interp(cells) > 0.5
        after_grid[~covered] = np.nan
        resampled = True
    both = np.isfinite(before.grid) & np.isfinite(after_grid)
    if not both.any():
        raise MissionValidationError("the before and after surveys do not overlap")
    difference = np.where(both, after_grid - before.grid, np.nan)
    mean_before, mean_after = float(before.grid[both].mean()), float(after_grid[both].mean())
    reduction = mean_before - mean_after
    return DustComparison(
        before=before, after_grid=after_grid, difference=difference,
        mean_before_ugm3=mean_before, mean_after_ugm3=mean_after, mean_reduction_ugm3=reduction,
        mean_reduction_percent=100.0 * reduction / mean_before if mean_before > 0 else math.nan,
        range_before=(float(before.grid[both].min()), float(before.grid[both].max())),
        range_after=(float(after_grid[both].min()), float(after_grid[both].max())),
        resampled=resampled)
