"""The fault campaigns of `bench faults`, one function per fault; each returns its JSON section."""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import random
import time
from pathlib import Path

import httpx
import pymap3d
from sqlalchemy import create_engine, select

from api.db import Sample
from autopilot_sim.ports import api_port, free_port_plan

from .api_stack import EmulatorProcess, free_udp_port
from .fault_runs import DEMO_WORLD, FaultStack, MissionRun, fault_stack, fly, wait_idle, watch_mission
from .mavlink_fuzz import FuzzTargets, corrupted_fields, read_params, send_fuzz

WATER_EXAMPLE = DEMO_WORLD.parent.parent.parent / "examples" / "water_normal.json"


def _water_all_sites(stack: FaultStack) -> dict:
    """The README's water survey: 20 river sites, five UAVs."""
    body = json.loads(WATER_EXAMPLE.read_text())
    return {**body, "name": "faults water (all sites)", "vehicles": stack.vehicles}


def _site_samples(stack: FaultStack, mission_id: int) -> list[tuple[int, str]]:
    engine = create_engine(stack.service.db_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(select(Sample.site_id, Sample.name).where(Sample.mission_id == mission_id,
                                                                         Sample.site_id.is_not(None))).all()
    finally:
        engine.dispose()
    return [(int(s), str(n)) for s, n in rows]


def service_kill(workdir: Path, vehicles: int, speedup: float, kills: int, seed: int) -> dict:
    """Water surveys of all 20 sites, each SIGKILLed once at a random moment of its flight, restarted and
    resumed. Lost: (site, indicator) pairs of the plan never stored; duplicated: rows beyond one per pair."""
    rng = random.Random(seed)
    runs = []
    # Five surveys of the whole river back to back: batteries three times the default, so the fifth
    # is not refused for a low battery.
    with fault_stack(workdir / "service_kill", vehicles, speedup, battery_mah=30000.0) as stack:
        for k in range(kills):
            body = _water_all_sites(stack)
            expected = {(int(f["properties"]["id"]), name) for f in body["sites"]["features"]
                        for name in ("pH", "DO", "COD", "NH3N", "TP")}
            c = stack.client()
            r = c.post("/missions", json=body)
            if r.status_code != 201:
                runs.append({"kill": k, "status": "refused", "message": r.text[:300]})
                continue
            mid = r.json()["id"]
            run = MissionRun(mid, "?")
            m = watch_mission(stack, c, mid, 300, run, stop_when=lambda m: m["status"] == "flying")
            flying = m.get("status") == "flying"
            delay = rng.uniform(2.0, 12.0) / speedup * 4.0  # 2-12 s of a 4x run's wall clock
            time.sleep(delay)
            samples_before = c.get(f"/missions/{mid}").json().get("samples", 0)
            c.close()
            stack.service.kill()
            stack.restart_service()
            c = stack.client()
            after = c.get(f"/missions/{mid}").json()
            resumed = False
            if after.get("status") == "interrupted":
                resumed = c.post(f"/missions/{mid}/resume").status_code == 200
            final = watch_mission(stack, c, mid, 600, run)
            wait_idle(c)
            c.close()
            pairs = _site_samples(stack, mid)
            stored = set(pairs)
            runs.append({"kill": k, "killed_while_flying": flying, "kill_after_s": round(delay, 2),
                         "samples_at_kill": samples_before, "status_after_restart": after.get("status"),
                         "resumed": resumed, "final_status": final.get("status"),
                         "samples": len(pairs), "samples_expected": len(expected),
                         "samples_lost": len(expected - stored), "samples_duplicated": len(pairs) - len(stored)})
        crashes = stack.emulator_crashes()
    return {"kills": kills, "vehicles": vehicles, "speedup": speedup, "runs": runs,
            "missions_lost": sum(1 for r in runs if r.get("final_status") != "done"),
            "samples_lost": sum(r.get("samples_lost", 0) for r in runs),
            "samples_duplicated": sum(r.get("samples_duplicated", 0) for r in runs),
            "resume_success": round(sum(1 for r in runs if r.get("resumed")) / max(len(runs), 1), 3),
            "emulator_crashes": crashes}


def _fleet_by_sysid(stack: FaultStack) -> dict[int, dict]:
    with stack.client() as c:
        return {int(v["sysid"]): v for v in c.get("/vehicles").json()}


def mavlink_fuzz(workdir: Path, vehicles: int, speedup: float, datagrams: int, seed: int) -> dict:
    """Forged and malformed datagrams to the service's GCS port and the vehicles' ports, with the fleet
    landed; then: are both processes alive, did a vehicle appear or change, does a mission still fly."""
    with fault_stack(workdir / "mavlink_fuzz", vehicles, speedup) as stack:
        before = _fleet_by_sysid(stack)
        params_before = {s: read_params(stack.vehicle_port(s), s) for s in before}
        targets = FuzzTargets(stack.service.gcs_port, {s: stack.vehicle_sockets(s) for s in before})
        t0 = time.monotonic()
        sent = send_fuzz(targets, datagrams, seed)
        fuzz_s = time.monotonic() - t0
        time.sleep(2.0)
        alive = {"service": stack.service.alive(), "emulator": stack.sim.alive()}
        after = _fleet_by_sysid(stack) if alive["service"] else {}
        phantoms = sorted(set(after) - set(before))
        corrupted = corrupted_fields(before, after)
        params_after = {s: read_params(stack.vehicle_port(s), s) for s in before} if alive["emulator"] else {}
        corrupted += [f"vehicle {s}: parameter {n} {v} -> {params_after.get(s, {}).get(n)}"
                      for s, vals in params_before.items() for n, v in vals.items()
                      if params_after.get(s, {}).get(n) != v]
        # /metrics sits at the service's root, beside /healthz, not under /api/v1
        metrics = httpx.get(stack.service.url + "/metrics", timeout=30.0,
                            headers={"Authorization": f"Bearer {stack.token}"}).text if alive["service"] else ""
        dropped = [line for line in metrics.splitlines() if line.startswith("uavc_mavlink_dropped")]
        run = fly(stack, "dust") if all(alive.values()) else MissionRun(None, "not flown")
        tracebacks = stack.sim.log().count("Traceback") + stack.service.log_path.read_text().count("Traceback")
        crashes = stack.emulator_crashes()
    return {"datagrams": sent["datagrams"], "seed": seed, "send_s": round(fuzz_s, 1), "sent": sent["sent"],
            "datagrams_back_to_fuzzer": sent["datagrams_back_to_fuzzer"], "messages_back": sent["messages_back"],
            "telemetry_messages_back": sent["telemetry_messages_back"], "processes_alive": alive,
            "real_vehicles": len(before), "phantom_vehicles": len(phantoms), "phantom_ids": phantoms[:20],
            "state_fields_corrupted": len(corrupted), "corrupted": corrupted[:20], "dropped_counters": dropped,
            "tracebacks_in_logs": tracebacks, "mission_after": run.to_json(), "emulator_crashes": crashes}


def _hog(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def _landing_errors(stack: FaultStack) -> dict[int, float]:
    out = {}
    for sysid, v in _fleet_by_sysid(stack).items():
        h = v["home"]
        if not all(isinstance(x, (int, float)) for x in (v["lat_deg"], v["lon_deg"], h["lat_deg"], h["lon_deg"])):
            out[sysid] = math.nan
            continue
        n, e, _ = pymap3d.geodetic2ned(v["lat_deg"], v["lon_deg"], h["alt_m"], h["lat_deg"], h["lon_deg"], h["alt_m"])
        out[sysid] = round(math.hypot(n, e), 2)
    return out


def cpu_starvation(workdir: Path, vehicles: int, speedup: float, hogs: int, kinds: tuple[str, ...]) -> dict:
    """Missions flown with `hogs` busy-loop processes beside the fleet (the machine's cores are shared);
    after each, where every vehicle landed relative to its home."""
    ctx = mp.get_context("spawn")
    procs = []
    flights = []
    with fault_stack(workdir / "cpu_starvation", vehicles, speedup) as stack:
        stop_at = time.monotonic() + 3600.0
        procs = [ctx.Process(target=_hog, args=(stop_at,), daemon=True) for _ in range(hogs)]
        try:
            for p in procs:
                p.start()
            for kind in kinds:
                run = fly(stack, kind)
                errors = _landing_errors(stack)
                flights.append({"mission": kind, **run.to_json(), "landing_error_m": errors})
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                with contextlib.suppress(Exception):
                    p.join(5)
        crashes = stack.emulator_crashes()
    worst = [e for f in flights for e in f["landing_error_m"].values()]
    return {"hogs": hogs, "vehicles": vehicles, "speedup": speedup, "flights": flights,
            "max_landing_error_m": None if not worst or any(math.isnan(e) for e in worst) else max(worst),
            "emulator_crashes": crashes}


def lossy(workdir: Path, vehicles: int, speedup: float, loss: float, jitter_ms: float, seed: int,
          kinds: tuple[str, ...] = ("dust", "water", "patrol")) -> dict:
    """Each mission flown on a clean link, then through a relay that drops `loss` of the datagrams each
    way and delays the rest by 0-`jitter_ms` ms (both stacks started the same way, the lossy one with the
    relay in place from the start, as a deployment on a bad radio link would be)."""
    from .lossy_relay import LossyRelay

    clean: dict[str, MissionRun] = {}
    with fault_stack(workdir / "lossy_clean", vehicles, speedup) as stack:
        for kind in kinds:
            clean[kind] = fly(stack, kind)
    relays: list[LossyRelay] = []

    @contextlib.contextmanager
    def relay_link(service_port: int):
        with LossyRelay(("127.0.0.1", service_port), loss, (0.0, jitter_ms / 1e3), seed) as relay:
            relays.append(relay)
            yield relay.port

    out: dict = {"loss": loss, "jitter_ms": [0.0, jitter_ms], "vehicles": vehicles, "speedup": speedup}
    with fault_stack(workdir / "lossy", vehicles, speedup, link=relay_link, ready_timeout_s=240.0) as stack:
        for kind in kinds:
            run = fly(stack, kind)
            ref = clean[kind]
            out[kind] = {"done": run.status == "done", "status": run.status, "samples": run.samples,
                         "clean_samples": ref.samples, "clean_status": ref.status,
                         "sample_ratio": round(run.samples / ref.samples, 3) if ref.samples else None,
                         "first_setpoint_s": run.to_json()["first_setpoint_s"],
                         "clean_first_setpoint_s": ref.to_json()["first_setpoint_s"],
                         "min_separation_m": run.to_json()["min_separation_m"],
                         "wall_s": round(run.wall_s, 1), **({"message": run.message} if run.message else {})}
        out["emulator_crashes"] = stack.emulator_crashes()
    out["relay"] = relays[0].stats.as_dict() if relays else None
    return out


def signing(workdir: Path, seed: int) -> dict:
    """An emulated vehicle with a signing key: how many unsigned, forged (wrong key) and replayed
    ARMs it obeys (bench/signing_probe.py), with a correctly signed ARM as the control."""
    from .signing_probe import measure_signing

    key = random.Random(seed).randbytes(32)
    workdir.mkdir(parents=True, exist_ok=True)
    base, _ = free_port_plan(1)
    sim = EmulatorProcess(1, 1.0, free_udp_port(), base, workdir / "signing_sim.log", DEMO_WORLD,
                          extra_args=["--signing-key", key.hex()])
    sim.start()
    try:
        return {"key": "random 32 bytes (seeded)", **measure_signing(api_port(0, base), key, sysid=1, attempts=3)}
    finally:
        sim.stop()
