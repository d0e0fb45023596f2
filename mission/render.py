"""Result output: PNG heat maps and track plots (matplotlib, Agg) and GeoJSON (RFC 7946, lon/lat).

Figures are built on `matplotlib.figure.Figure` objects with their own Agg canvas, never through
pyplot, so nothing leaks into global state and rendering is safe from worker threads.
Plots are in map view: east to the right, north up.
"""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from shapely.geometry import Polygon

from gcs.frames import FleetFrame

from .dust_eval import DustComparison, DustSurvey
from .errors import MissionValidationError
from .geo import local_to_lonlat

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PM25_LABEL = "PM2.5 (µg/m³)"


def _png(fig: Figure, dpi: int = 110) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _grid_parts(survey_or_grid) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(north axis, east axis, grid, cell) of a DustSurvey or a (north_m, east_m, grid) tuple."""
    if isinstance(survey_or_grid, DustSurvey):
        s = survey_or_grid
        return s.north_m, s.east_m, s.grid, s.cell_m
    try:
        north, east, grid = (np.asarray(x, dtype=float) for x in survey_or_grid)
    except (TypeError, ValueError) as exc:
        raise MissionValidationError("heat map needs a DustSurvey or a (north_m, east_m, grid) tuple") from exc
    if grid.shape != (len(north), len(east)):
        raise MissionValidationError(f"grid of shape {grid.shape} does not match axes of {len(north)} x {len(east)}")
    cell = float(north[1] - north[0]) if len(north) > 1 else float(east[1] - east[0]) if len(east) > 1 else 1.0
    return north, east, grid, cell


def _extent(north: np.ndarray, east: np.ndarray, cell: float) -> tuple[float, float, float, float]:
    return (east[0] - cell / 2, east[-1] + cell / 2, north[0] - cell / 2, north[-1] + cell / 2)


def _draw_grid(ax, fig: Figure, north, east, grid, cell, title, vmin, vmax, cmap, label):
    masked = np.ma.masked_invalid(grid)
    image = ax.imshow(masked, origin="lower", extent=_extent(north, east, cell), cmap=cmap, vmin=vmin,
                      vmax=vmax, interpolation="nearest", aspect="equal")
    ax.set_title(title)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    fig.colorbar(image, ax=ax, label=label, shrink=0.85)
    return image


def heatmap_png(survey_or_grid, title: str = "PM2.5", vmin: float | None = None, vmax: float | None = None,
                cmap: str = "inferno_r", show_samples: bool = True) -> bytes:
    """Heat map of a DustSurvey (with its sample positions) or of a (north_m, east_m, grid) tuple."""
    north, east, grid, cell = _grid_parts(survey_or_grid)
    fig = Figure(figsize=(6.0, 5.0))
    ax = fig.add_subplot()
    _draw_grid(ax, fig, north, east, grid, cell, title, vmin, vmax, cmap, PM25_LABEL)
    if show_samples and isinstance(survey_or_grid, DustSurvey) and len(survey_or_grid.points_ne):
        pts = survey_or_grid.points_ne
        ax.plot(pts[:, 1], pts[:, 0], ".", color="white", markersize=1.5, alpha=0.6)
    return _png(fig)


def comparison_png(comparison: DustComparison, cmap: str = "inferno_r", diff_cmap: str = "RdBu_r") -> bytes:
    """Before, after and after - before side by side; before and after share one colour scale."""
    before = comparison.before
    both = np.concatenate([before.grid[np.isfinite(before.grid)],
                           comparison.after_grid[np.isfinite(comparison.after_grid)]])
    vmin, vmax = (float(both.min()), float(both.max())) if len(both) else (None, None)
    diff = comparison.difference
    span = float(np.nanmax(np.abs(diff))) if np.isfinite(diff).any() else 1.0
    fig = Figure(figsize=(16.0, 5.0))
    axes = fig.subplots(1, 3)
    north, east, cell = before.north_m, before.east_m, before.cell_m
    _draw_grid(axes[0], fig, north, east, before.grid, cell, f"before: {comparison.range_before[0]:.1f}-"
               f"{comparison.range_before[1]:.1f}", vmin, vmax, cmap, PM25_LABEL)
    _draw_grid(axes[1], fig, north, east, comparison.after_grid, cell, f"after: {comparison.range_after[0]:.1f}-"
               f"{comparison.range_after[1]:.1f}", vmin, vmax, cmap, PM25_LABEL)
    _draw_grid(axes[2], fig, north, east, diff, cell,
               f"after - before: mean {-comparison.mean_reduction_ugm3:+.1f} "
               f"({-comparison.mean_reduction_percent:+.1f} %)", -span, span, diff_cmap, "Δ PM2.5 (µg/m³)")
    return _png(fig)


def patrol_png(tracks: Mapping[int, np.ndarray], area: Polygon | None = None,
               intruder_tracks: Mapping[int, np.ndarray] | None = None, title: str = "patrol") -> bytes:
    """Tracks ((T, >=3) rows t_s, north, east[, down]) over the area, map view."""
    fig = Figure(figsize=(6.5, 6.0))
    ax = fig.add_subplot()
    if area is not None:
        for ring in [area.exterior, *area.interiors]:
            xy = np.asarray(ring.coords)
            ax.plot(xy[:, 1], xy[:, 0], "k-", linewidth=1.2)
    for uav, track in sorted(tracks.items()):
        t = np.asarray(track, dtype=float)
        ax.plot(t[:, 2], t[:, 1], "-", linewidth=1.0, label=f"UAV {uav}")
    for iid, track in sorted((intruder_tracks or {}).items()):
        t = np.asarray(track, dtype=float)
        ax.plot(t[:, 2], t[:, 1], "r--", linewidth=1.0, label=f"intruder {iid}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    if tracks or intruder_tracks:
        ax.legend(loc="best", fontsize="small")
    return _png(fig)


# -- GeoJSON ---------------------------------------------------------------------------------------------

def _round(lonlat: np.ndarray) -> list:
    return np.round(lonlat, 8).tolist()  # 1e-8 degrees ~ 1 mm


def survey_geojson(survey: DustSurvey, frame: FleetFrame) -> dict:
    """FeatureCollection: every in-area grid cell as a Polygon (property pm25) and every reading as a Point."""
    centres = survey.cell_centres()
    values = survey.grid.ravel()
    keep = np.isfinite(values)
    centres, values = centres[keep], values[keep]
    h = 0.5 * survey.cell_m
    # Corners counter-clockwise in lon/lat (right-hand rule of RFC 7946): SW, SE, NE, NW, SW.
    offsets = np.array([[-h, -h], [-h, h], [h, h], [h, -h], [-h, -h]])
    corners = (centres[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
    ring_lonlat = local_to_lonlat(frame, corners).reshape(len(centres), 5, 2) if len(centres) else np.zeros((0, 5, 2))
    ring_lonlat[:, -1] = ring_lonlat[:, 0]  # exactly closed after the conversion
    features = [{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [_round(ring)]},
                 "properties": {"kind": "cell", "pm25": round(float(v), 3), "north_m": round(float(c[0]), 2),
                                "east_m": round(float(c[1]), 2)}}
                for ring, v, c in zip(ring_lonlat, values, centres, strict=True)]
    if len(survey.points_ne):
        pts = local_to_lonlat(frame, survey.points_ne)
        features += [{"type": "Feature", "geometry": {"type": "Point", "coordinates": _round(p)},
                      "properties": {"kind": "sample", "pm25": round(float(v), 3)}}
                     for p, v in zip(pts, survey.values, strict=True)]
    return {"type": "FeatureCollection", "features": features,
            "properties": {"method": survey.method, "units": "ug/m3", "cell_m": survey.cell_m}}


def tracks_geojson(tracks: Mapping[int, np.ndarray], frame: FleetFrame) -> dict:
    """FeatureCollection of one LineString per UAV ([lon, lat, alt AMSL]); a one-sample track is a Point."""
    features = []
    for uav, track in sorted(tracks.items()):
        t = np.asarray(track, dtype=float)
        if t.ndim != 2 or t.shape[1] < 3 or len(t) == 0:
            raise MissionValidationError(f"track of {uav} must be (T, 4) rows t_s, north, east, down")
        ned = t[:, 1:4] if t.shape[1] >= 4 else np.column_stack([t[:, 1:3], np.zeros(len(t))])
        lat, lon, alt = frame.geodetic(ned)
        coords = np.column_stack([np.atleast_1d(lon), np.atleast_1d(lat)])
        positions = [[*p, round(float(a), 2)] for p, a in zip(_round(coords), np.atleast_1d(alt), strict=True)]
        geometry = {"type": "LineString", "coordinates": positions} if len(positions) >= 2 else \
            {"type": "Point", "coordinates": positions[0]}
        features.append({"type": "Feature", "geometry": geometry,
                         "properties": {"uav": int(uav), "start_s": float(t[0, 0]), "end_s": float(t[-1, 0])}})
    return {"type": "FeatureCollection", "features": features}
