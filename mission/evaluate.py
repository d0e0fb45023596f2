"""A flown mission's samples in, its evaluated result and rendered artefacts out (pure: no I/O).

Samples arrive as parallel arrays (vehicle, time_s, name, value, ned_m, site), the shape the
API reads from its database. Each mission type gets its evaluation:
- dust_monitoring: PM2.5 readings mapped to a grid over the area (method chosen by
  cross-validated error), statistics, and, for an 'after' survey with its 'before', the reduction;
- water_sampling: samples per site for the mission's period, the fuzzy comprehensive evaluation;
- patrol: tracks, coverage, revisit time, minimum separations, intruder encounters.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon

from . import dust_eval, geo, patrol_eval, water_eval
from .errors import MissionError
from .plan import MissionPlan

GEOJSON = "application/geo+json"
PNG = "image/png"
Samples = Mapping[str, np.ndarray]


@dataclass
class Evaluation:
    result: dict
    artifacts: dict[str, tuple[str, bytes]] = field(default_factory=dict)


def _select(samples: Samples, name: str) -> dict[str, np.ndarray]:
    keep = samples["name"] == name
    return {k: v[keep] for k, v in samples.items()}


def _area(plan: MissionPlan) -> Polygon:
    coords = plan.extra.get("area_ne") or []
    if len(coords) < 4:
        raise MissionError("the plan has no survey area")
    return Polygon(coords)


def _survey(plan: MissionPlan, spec: Mapping, samples: Samples):
    pm = _select(samples, "PM25")
    if len(pm["value"]) < 10:
        raise MissionError(f"only {len(pm['value'])} PM2.5 readings were recorded; a map needs at least 10")
    return dust_eval.evaluate_survey(pm["ned_m"][:, :2], pm["value"], _area(plan), cell_m=float(spec.get("cell_m", 10)))


def evaluate_dust(plan: MissionPlan, spec: Mapping, samples: Samples,
                  before: tuple[Mapping, MissionPlan, Samples] | None = None) -> Evaluation:
    from . import render  # matplotlib: imported where a map is drawn, not by every importer

    survey = _survey(plan, spec, samples)
    frame = plan.frame
    result = {"type": "dust_monitoring", "phase": spec.get("phase", "before"), "survey": survey.to_dict()}
    artifacts = {"result.geojson": (GEOJSON, json.dumps(render.survey_geojson(survey, frame)).encode())}
    title = f"PM2.5 {spec.get('phase', 'before')} (ug/m3)"
    if before is not None:
        b_spec, b_plan, b_samples = before
        before_survey = _survey(b_plan, b_spec, b_samples)
        comparison = dust_eval.compare_surveys(before_survey, survey)
        result["comparison"] = comparison.to_dict()
        artifacts["map.png"] = (PNG, render.comparison_png(comparison))
    else:
        artifacts["map.png"] = (PNG, render.heatmap_png(survey, title))
    return Evaluation(result, artifacts)


def water_site_means(samples: Samples) -> dict[int, dict[str, float]]:
    """Mean of each indicator per site (a site sampled twice in one mission is averaged)."""
    out: dict[int, dict[str, float]] = {}
    for site in sorted(set(int(s) for s in samples["site"] if s >= 0)):
        at = samples["site"] == site
        values = {}
        for name in water_eval.INDICATORS:
            v = samples["value"][at & (samples["name"] == name)]
            if len(v):
                values[name] = float(np.mean(v))
        if len(values) == len(water_eval.INDICATORS):
            out[site] = values
    return out


def evaluate_water(plan: MissionPlan, spec: Mapping, samples: Samples) -> Evaluation:
    period = spec.get("period", "normal")
    waterbody = spec.get("waterbody", "river")
    means = water_site_means(samples)
    planned = sorted(int(s) for leg in plan.legs for s in leg.site_ids)
    if not means:
        raise MissionError("no complete water sample was recorded")
    ws = water_eval.evaluate_watershed({s: {period: v} for s, v in means.items()}, waterbody)
    sites_ne = plan.extra.get("sites", {})
    features = []
    frame = plan.frame
    for site, ev in ws.sites.items():
        where = sites_ne.get(str(site)) or sites_ne.get(site)
        if where is None:
            continue
        lon, lat = (float(x) for x in geo.local_to_lonlat(frame, np.array([where]))[0])
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
                         "properties": {"site": site, "period": period, **means[site],
                                        "class": water_eval.class_name(ev.water_class),
                                        "class_label": water_eval.class_label(ev.water_class), "pi": round(ev.pi, 3),
                                        "mild_pollution": ev.mild_pollution}})
    result = {"type": "water_sampling", "period": period, "watershed": spec.get("watershed"),
              "sites_planned": planned, "sites_sampled": sorted(means),
              "sites_missing": sorted(set(planned) - set(means)), "samples": {str(k): v for k, v in means.items()},
              "evaluation": ws.to_dict()}
    artifacts = {"result.geojson": (GEOJSON, json.dumps({"type": "FeatureCollection", "features": features}).encode()),
                 "map.png": (PNG, _water_png(features, period))}
    return Evaluation(result, artifacts)


def evaluate_watershed_samples(name: str, missions: Sequence[tuple[int, str, str, Samples]]) -> dict:
    """Every finished water mission of a watershed: per site, each period's mean over the missions."""
    per_site: dict[int, dict[str, list[dict[str, float]]]] = {}
    waterbodies = set()
    for _mid, period, waterbody, samples in missions:
        waterbodies.add(waterbody)
        for site, values in water_site_means(samples).items():
            per_site.setdefault(site, {}).setdefault(period, []).append(values)
    if not per_site:
        raise MissionError(f"watershed {name!r} has no complete water samples")
    if len(waterbodies) > 1:
        raise MissionError(f"watershed {name!r} mixes river and lake missions")
    sites = {s: {p: {k: float(np.mean([v[k] for v in rows])) for k in water_eval.INDICATORS}
                 for p, rows in periods.items()} for s, periods in per_site.items()}
    ws = water_eval.evaluate_watershed(sites, waterbodies.pop())
    return {"watershed": name, "missions": [m[0] for m in missions], "evaluation": ws.to_dict()}


def evaluate_patrol(plan: MissionPlan, spec: Mapping, samples: Samples) -> Evaluation:
    from . import render  # matplotlib: imported where a map is drawn, not by every importer

    track = _select(samples, "TRACK")
    if len(track["time_s"]) < 2:
        raise MissionError("no track was recorded")
    tracks = {int(s): np.column_stack([track["time_s"][track["vehicle"] == s], track["ned_m"][track["vehicle"] == s]])
              for s in np.unique(track["vehicle"])}
    intr = _select(samples, "INTRUDER")
    intruders = {int(s): np.column_stack([intr["time_s"][intr["vehicle"] == s], intr["ned_m"][intr["vehicle"] == s]])
                 for s in np.unique(intr["vehicle"])} or None
    coords = plan.extra.get("area_ne") or []
    area = Polygon(coords) if len(coords) >= 4 else None
    res = patrol_eval.evaluate_patrol(tracks, area, float(spec.get("sensor_radius_m", 25.0)), intruders)
    result = {"type": "patrol", "laps": plan.extra.get("laps"), "formation": plan.extra.get("formation"),
              "avoidance": plan.extra.get("avoidance", "filter"), **res.to_dict()}
    frame = plan.frame
    artifacts = {"result.geojson": (GEOJSON, json.dumps(render.tracks_geojson(tracks, frame)).encode()),
                 "map.png": (PNG, render.patrol_png(tracks, area))}
    return Evaluation(result, artifacts)


def evaluate_mission(plan: MissionPlan, spec: Mapping, samples: Samples,
                     before_samples: tuple[Mapping, MissionPlan, Samples] | None = None) -> Evaluation:
    if plan.kind == "dust_monitoring":
        return evaluate_dust(plan, spec, samples, before_samples)
    if plan.kind == "water_sampling":
        return evaluate_water(plan, spec, samples)
    if plan.kind == "patrol":
        return evaluate_patrol(plan, spec, samples)
    raise MissionError(f"unknown mission type {plan.kind!r}")


def _water_png(features: list[dict], period: str) -> bytes:
    """Sites on a lon/lat map coloured by class, PI written next to each."""
    import io

    from matplotlib.figure import Figure

    colours = {"I": "#1a9850", "II": "#91cf60", "III": "#fee08b", "IV": "#fc8d59", "V": "#d73027",
               water_eval.WORSE_THAN_V_NAME: "#5e3c99"}
    fig = Figure(figsize=(7, 6), dpi=100)
    ax = fig.add_subplot()
    for f in features:
        lon, lat = f["geometry"]["coordinates"]
        p = f["properties"]
        ax.scatter([lon], [lat], s=120, color=colours.get(p["class"], "grey"), edgecolor="black", zorder=3)
        # the class's name, not its label: matplotlib's bundled font has no CJK glyph for 劣V
        ax.annotate(f"{p['site']}: {p['class']} ({p['pi']:.2f})", (lon, lat), textcoords="offset points",
                    xytext=(6, 6), fontsize=8)
    for name, colour in colours.items():
        ax.scatter([], [], color=colour, edgecolor="black", label=f"class {name}")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    ax.set_title(f"Water quality per site, {period} period (class, PI)")
    ax.ticklabel_format(useOffset=False)
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()
