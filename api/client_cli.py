"""`uavcluster mission ...`: a small HTTP client of the service, with a progress bar while a mission flies.

    uavcluster mission create examples/dust_before.json --wait
    uavcluster mission list
    uavcluster mission result 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .settings import UavClusterSettings
from .status import TERMINAL, MissionStatus


def add_arguments(p: argparse.ArgumentParser) -> None:
    config = UavClusterSettings()  # UAVCLUSTER_URL, UAVCLUSTER_TOKEN
    p.add_argument("--url", default=config.url, help="the service (default $UAVCLUSTER_URL or http://127.0.0.1:8000)")
    p.add_argument("--token", default=config.token or os.environ.get("TOKEN"),
                   help="bearer token (default: $UAVCLUSTER_TOKEN or $TOKEN)")
    sub = p.add_subparsers(dest="mission_action", required=True)
    create = sub.add_parser("create", help="submit a mission from a JSON file")
    create.add_argument("file", type=Path)
    create.add_argument("--wait", action="store_true", help="show progress until the mission ends")
    create.add_argument("--json", action="store_true", help="print the mission as JSON")
    watch = sub.add_parser("watch", help="show a mission's progress until it ends")
    watch.add_argument("id", type=int)
    sub.add_parser("list", help="missions, newest first")
    summary = sub.add_parser("summary", help="the evaluated result in a few lines")
    summary.add_argument("id", type=int)
    compare = sub.add_parser("compare", help="before/after PM2.5 comparison of two dust surveys")
    compare.add_argument("before", type=int)
    compare.add_argument("after", type=int)
    watershed = sub.add_parser("watershed", help="evaluation of every water mission of a watershed")
    watershed.add_argument("name")
    for name in ("show", "result", "abort", "resume"):
        q = sub.add_parser(name, help=f"{name} a mission")
        q.add_argument("id", type=int)


def _mission_line(m: dict) -> str:
    took = ""
    if m.get("started_at") and m.get("finished_at"):
        from datetime import datetime

        seconds = (datetime.fromisoformat(m["finished_at"]) - datetime.fromisoformat(m["started_at"])).total_seconds()
        took = f" in {seconds:.0f} s"
    setpoint = ""
    if m.get("first_setpoint_ms"):
        setpoint = f", first setpoint {m['first_setpoint_ms']:.0f} ms after submission"
    note = f" ({m['message']})" if m.get("message") else ""
    return (f"mission {m['id']} {m['type']}: {m['status']}{took}, {round(100 * m['progress'])} %, "
            f"{m.get('samples', 0)} samples{setpoint}{note}")


def _watch(client, mission_id: int, stream) -> dict:
    from tqdm import tqdm

    with tqdm(total=100, desc=f"mission {mission_id}", unit="%", file=stream,
              bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}") as bar:
        while True:
            m = client.get(f"/missions/{mission_id}").raise_for_status().json()
            bar.n = round(100 * m["progress"])
            bar.set_description_str(f"mission {mission_id} {m['status']:<10} {m.get('samples', 0):>5} samples")
            if m["status"] in TERMINAL:
                return m
            time.sleep(0.5)


def run(args: argparse.Namespace) -> int:
    import httpx

    if not args.token:
        print("uavcluster mission: give --token or set TOKEN (see `uavcluster officer add`)", file=sys.stderr)
        return 2
    client = httpx.Client(base_url=args.url.rstrip("/") + "/api/v1", timeout=30.0,
                          headers={"Authorization": f"Bearer {args.token}"})
    try:
        if args.mission_action == "create":
            try:
                body = json.loads(args.file.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                print(f"uavcluster mission: cannot read {args.file}: {exc}", file=sys.stderr)
                return 2
            r = client.post("/missions", json=body)
            if r.status_code != 201:
                print(f"uavcluster mission: rejected ({r.status_code}): {r.json().get('detail')}", file=sys.stderr)
                return 1
            m = r.json()
            print(f"mission {m['id']} ({m['type']}) accepted, vehicles {m['vehicles']}", file=sys.stderr)
            if args.wait:
                m = _watch(client, m["id"], sys.stderr)
            print(json.dumps(m) if args.json else _mission_line(m))
            return 0 if m["status"] not in TERMINAL or m["status"] == MissionStatus.DONE else 1
        if args.mission_action == "watch":
            m = _watch(client, args.id, sys.stderr)
            print(json.dumps(m))
            return 0 if m["status"] == MissionStatus.DONE else 1
        if args.mission_action in ("summary", "compare", "watershed"):
            path = {"summary": lambda: f"/missions/{args.id}/result",
                    "compare": lambda: f"/dust/comparison?before={args.before}&after={args.after}",
                    "watershed": lambda: f"/watersheds/{args.name}/evaluation"}[args.mission_action]()
            r = client.get(path)
            if r.status_code >= 400:
                print(f"uavcluster mission: {r.status_code}: {r.json().get('detail')}", file=sys.stderr)
                return 1
            print("\n".join(summarise(r.json())))
            return 0
        if args.mission_action == "list":
            r = client.get("/missions")
        elif args.mission_action == "show":
            r = client.get(f"/missions/{args.id}")
        elif args.mission_action == "result":
            r = client.get(f"/missions/{args.id}/result")
        else:
            r = client.post(f"/missions/{args.id}/{args.mission_action}")
        if r.status_code >= 400:
            print(f"uavcluster mission: {r.status_code}: {r.json().get('detail')}", file=sys.stderr)
            return 1
        print(json.dumps(r.json(), indent=2))
        return 0
    except httpx.HTTPError as exc:
        print(f"uavcluster mission: {args.url}: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()


def _water_lines(ev: dict) -> list[str]:
    from mission.water_eval import CLASS_LABELS, REPORTED_CLASSES

    labels = dict(zip(REPORTED_CLASSES, CLASS_LABELS, strict=True))  # worse_than_V is written 劣V
    o = ev["overall"]
    lines = [f"watershed: class {labels.get(o['class'], o['class'])} ({o['status']}), PI {o['pi']:.3f}; "
             f"mean site PI {ev['mean_site_pi']:.3f}",
             "sites per class: " + ", ".join(f"{labels.get(k, k)} {v}" for k, v in ev["class_counts"].items()),
             "mild pollution (PI > 0.4): " + (", ".join(f"site {s}" for s in ev["mild_pollution_sites"]) or "none")]
    lines += [f"  site {s['site']:>3}: class {labels.get(s['class'], s['class']):<3} PI {s['pi']:.3f}"
              for s in ev["sites"]]
    return lines


def summarise(result: dict) -> list[str]:
    """A few readable lines of a result, a comparison or a watershed evaluation."""
    if "comparison" in result and "survey" not in result or result.get("type") == "dust_monitoring":
        lines = []
        if "survey" in result:
            s = result["survey"]
            g = s["grid_stats"]
            lines.append(f"PM2.5 {result.get('phase', '')}: {g['min']:.1f}-{g['max']:.1f} ug/m3 (mean {g['mean']:.1f}) "
                         f"from {s['sample_count']} readings, map by {s['method']} "
                         f"(cross-validated RMSE {s['cv_rmse'][s['method']]:.2f} ug/m3)")
        if "comparison" in result:
            c = result["comparison"]
            lines.append(f"before {c['range_before'][0]:.1f}-{c['range_before'][1]:.1f}, after "
                         f"{c['range_after'][0]:.1f}-{c['range_after'][1]:.1f} ug/m3: mean reduction "
                         f"{c['mean_reduction_ugm3']:.1f} ug/m3 ({c['mean_reduction_percent']:.1f} %)")
        return lines
    if result.get("type") == "water_sampling":
        return [f"{len(result['sites_sampled'])} sites sampled in the {result['period']} period"
                + (f", missing {result['sites_missing']}" if result["sites_missing"] else ""),
                *_water_lines(result["evaluation"])]
    if "watershed" in result and "evaluation" in result:
        return [f"watershed {result['watershed']!r} from missions {result['missions']}",
                *_water_lines(result["evaluation"])]
    if result.get("type") == "patrol":
        return [f"patrol ({result['formation']}, {result['laps']} lap(s)): coverage {result['coverage_percent']} %, "
                f"revisit mean {result['revisit_mean_s']} s / max {result['revisit_max_s']} s",
                f"minimum separation {result['min_separation_m']} m (UAVs {result['min_separation_pair']}), "
                f"intruder encounters {result['encounter_count']}"]
    return [json.dumps(result)[:2000]]
