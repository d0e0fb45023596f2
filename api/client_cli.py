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

TERMINAL = ("done", "failed", "aborted", "interrupted")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("UAVCLUSTER_URL", "http://127.0.0.1:8000"))
    p.add_argument("--token", default=os.environ.get("UAVCLUSTER_TOKEN") or os.environ.get("TOKEN"),
                   help="bearer token (default: $UAVCLUSTER_TOKEN or $TOKEN)")
    sub = p.add_subparsers(dest="mission_action", required=True)
    create = sub.add_parser("create", help="submit a mission from a JSON file")
    create.add_argument("file", type=Path)
    create.add_argument("--wait", action="store_true", help="show progress until the mission ends")
    watch = sub.add_parser("watch", help="show a mission's progress until it ends")
    watch.add_argument("id", type=int)
    sub.add_parser("list", help="missions, newest first")
    for name in ("show", "result", "abort", "resume"):
        q = sub.add_parser(name, help=f"{name} a mission")
        q.add_argument("id", type=int)


def _watch(client, mission_id: int, stream) -> dict:
    from tqdm import tqdm

    with tqdm(total=100, desc=f"mission {mission_id}", unit="%", file=stream,
              bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}") as bar:
        while True:
            m = client.get(f"/missions/{mission_id}").raise_for_status().json()
            bar.n = round(100 * m["progress"])
            bar.set_postfix_str(f"{m['status']}, {m.get('samples', 0)} samples")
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
            print(json.dumps(m))
            return 0 if m["status"] in ("done", "queued", "planning", "flying") else 1
        if args.mission_action == "watch":
            m = _watch(client, args.id, sys.stderr)
            print(json.dumps(m))
            return 0 if m["status"] == "done" else 1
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
