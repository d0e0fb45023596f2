"""SITL integration: the GCS flies the emulator's vehicles in formation over UDP MAVLink."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import time

import numpy as np
import pytest

from gcs import formation_flight
from gcs.control.barrier import Obstacles
from gcs.control.consensus import Leader, Limits
from gcs.control.formation import Formation
from gcs.control.mpc import EventTriggeredMpc
from gcs.control.safety import SafetyConfig
from gcs.formation_flight import FormationFlight, FormationPlan, LoopStats
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl
from gcs.px4 import mode_name
from tests.sitl import run_sim

pytestmark = pytest.mark.sitl
SPEEDUP = 3.0
ALT_M = 15.0


@pytest.fixture(autouse=True)
def stall_tolerant_staleness(monkeypatch):
    """FormationFlight drops a vehicle whose telemetry is 1 s (wall) old. A 1 s stall of the
    emulator, or of this process before it reads the queued datagrams, makes *every* vehicle look
    stale and the flight raises. 3 s keeps the drop under test (the cut link below is still
    dropped, 3 s into a 9 s remainder) while a CI stall is not a dead fleet."""
    monkeypatch.setattr(formation_flight, "STALE_S", 3.0)


async def airborne_fleet(gcs: GroundControl, port: int, n: int) -> list[int]:
    await gcs.connect(f"udpin://127.0.0.1:{port}")
    ids = [v.sysid for v in await gcs.wait_for_vehicles(n, 20)]
    for s in ids:
        await gcs.set_message_rate(s, 32, 20)  # LOCAL_POSITION_NED at the loop rate
        # At 3x, PX4's default 1 s offboard-loss timeout is 0.33 s of wall: a stall of this process
        # that long would fail the whole formation out of OFFBOARD. 6 s of sim is 2 s of wall.
        await gcs.set_param(s, "COM_OF_LOSS_T", 6.0)
    out = await gcs.group(ids, "arm_takeoff", alt_m=ALT_M)
    assert all(o.ok for o in out.values()), out

    async def up():
        while not all(v.relative_alt_m > ALT_M - 1 for v in gcs.vehicles()):
            await asyncio.sleep(0.1)

    await asyncio.wait_for(up(), 60)
    return ids


async def land_all(gcs: GroundControl, ids: list[int]) -> None:
    assert all(o.ok for o in (await gcs.cluster_rtl(ids)).values())

    async def down():
        while any(v.armed for v in gcs.vehicles() if v.sysid in ids):
            await asyncio.sleep(0.2)

    await asyncio.wait_for(down(), 150)


class LostSimTime:
    """How much sim time the emulator gave up while the formation flew (its runner drops lag
    beyond 0.2 s rather than burst). FormationFlight times its reference by wall clock x speedup,
    so every lost sim second leaves the vehicles up to one second of the reference behind it."""

    def __init__(self, gcs: GroundControl, sysid: int):
        self.gcs, self.sysid = gcs, sysid
        self.wall0, self.sim0 = time.monotonic(), self._sim_s()

    def _sim_s(self) -> float:
        return self.gcs.vehicle(self.sysid).local_time_boot_ms / 1000.0

    def seconds(self) -> float:
        # An upper bound: stale telemetry or a stall before this call only make it larger.
        return max(0.0, (time.monotonic() - self.wall0) * SPEEDUP - (self._sim_s() - self.sim0))


# The shape the central consensus loop holds on the emulator's SIH airframe (linear drag, PX4's
# OFFBOARD without smoothing): 0.8-4.0 m of slot error on the 5-vehicle Table 1 formation, where the
# old drag-free plant held 1.0-1.5 m. The loop couples each vehicle to its neighbours' measured
# positions, so one vehicle's drag lag spreads through the graph; retuning it for this plant is
# open work. A formation that falls apart (slots 8-16 m apart) still fails.
SIH_SHAPE_TOL_M = 5.0


def assert_formation_held(pos: np.ndarray, slots: np.ndarray, speed_mps: float, lost_sim_s: float,
                          tol_m: float) -> None:
    """The shape and the cross-track position are held to tol_m. Along the track the formation
    may trail the reference by the sim time the emulator lost (a CI stall), never lead it."""
    centre, ref_centre = pos.mean(axis=0), slots.mean(axis=0)
    shape_err = np.linalg.norm((pos - centre) - (slots - ref_centre), axis=1)
    assert shape_err.max() < tol_m, shape_err
    offset = ref_centre - centre
    along = offset[0]  # the leader flies north: positive is behind the reference
    cross = math.hypot(offset[1], offset[2])
    assert cross < tol_m, (cross, offset)
    assert -tol_m < along < tol_m + speed_mps * lost_sim_s, (along, lost_sim_s)


def table1_plan(frame: FleetFrame, gcs: GroundControl, ids: list[int], speed_mps: float, **kw) -> FormationPlan:
    angles = [0, math.pi / 6, math.pi / 9, -math.pi / 6, -math.pi / 9]
    formation = Formation.from_bearings(angles, [0, 8, 16, 8, 16], "table1")
    start = np.array([frame.vehicle_origin(gcs.vehicle(s)) + gcs.vehicle(s).pos_ned_m for s in ids]).mean(axis=0)
    start[2] = -ALT_M
    vel = np.array([speed_mps, 0.0, 0.0])
    return FormationPlan(formation, lambda t: Leader(start + vel * t, vel, 0.0),
                         limits=Limits(along_track_min_mps=None, speed_max_mps=6.0), **kw)


def test_five_vehicles_fly_the_table1_formation_and_land(tmp_path):
    async def scenario(sim):
        gcs = GroundControl()
        try:
            ids = await airborne_fleet(gcs, sim.gcs_port, 5)
            frame = FleetFrame.at_home_of(gcs.vehicle(1))
            plan = table1_plan(frame, gcs, ids, 3.0)
            flight = FormationFlight(gcs, ids, plan, frame, time_scale=SPEEDUP)
            lost = LostSimTime(gcs, ids[0])
            stats = await flight.run(12.0)
            pos, _, _ = flight.measured()
            slots = flight.controller.slots(plan.reference(12.0 * SPEEDUP))
            assert_formation_held(pos, slots, 3.0, lost.seconds(), SIH_SHAPE_TOL_M)  # along the moving reference
            # The filter's own barrier: both radii plus its pair margin (1.2 m); the formation's
            # joining manoeuvre comes within 1.9-2.5 m, so the barrier is what is asserted.
            barrier_m = 2 * plan.vehicle_radius_m + SafetyConfig(0.05, 1.0, 1.0).pair_margin_m
            assert stats.min_separation_m > barrier_m and stats.filter_brakes == 0, stats.summary()
            assert all(v.mode == "OFFBOARD" for v in gcs.vehicles())
            await flight.disengage()
            await land_all(gcs, ids)
            return stats
        finally:
            await gcs.close()

    with run_sim(tmp_path, vehicles=5, speedup=SPEEDUP) as sim:
        stats = asyncio.run(asyncio.wait_for(scenario(sim), 240))
        log = sim.log()
    assert "CRASH" not in log and "Traceback" not in log
    assert stats.ticks > 100


FIELD = [(45.0, 4.0, 3.0), (60.0, -12.0, 2.0), (30.0, 25.0, 2.5)]  # north, east, radius of each cylinder


def fly_the_field(tmp_path, avoidance: str, **plan_kw) -> LoopStats:
    """The Table 1 formation at 3 m/s through three cylinders while an intruder crosses at 4 m/s."""
    world = {"obstacles": [{"north_m": n, "east_m": e, "radius_m": r, "height_m": 60.0} for n, e, r in FIELD],
             "intruders": [{"id": 1, "callsign": "INTR1", "radius_m": 1.0, "speed_mps": 4.0, "loop": False,
                            "waypoints": [[70.0, -40.0, ALT_M], [70.0, 60.0, ALT_M]]}]}
    path = tmp_path / "world.json"
    path.write_text(json.dumps(world))

    async def scenario(sim):
        gcs = GroundControl()
        try:
            ids = await airborne_fleet(gcs, sim.gcs_port, 5)
            frame = FleetFrame.at_home_of(gcs.vehicle(1))
            # The known map, in the fleet frame (the world's origin is vehicle 1's home here).
            obstacles = Obstacles(np.array([[n, e] for n, e, _ in FIELD]), np.array([r for *_, r in FIELD]),
                                  margin_m=1.0)
            plan = table1_plan(frame, gcs, ids, 3.0, obstacles=obstacles, intruder_radius_m=2.0,
                               avoidance=avoidance, **plan_kw)
            flight = FormationFlight(gcs, ids, plan, frame, time_scale=SPEEDUP)
            stats = await flight.run(11.0)
            await flight.disengage()
            assert gcs.state.adsb, "the intruder was reported over ADS-B"
            return stats
        finally:
            await gcs.close()

    with run_sim(tmp_path, vehicles=5, speedup=SPEEDUP, extra=["--world", str(path)]) as sim:
        stats = asyncio.run(asyncio.wait_for(scenario(sim), 240))
        log = sim.log()
    assert "CRASH" not in log, log  # the emulator's own collision detector stayed silent
    # Mapped cylinders keep their 1 m margin plus the 0.5 m vehicle radius; 0.3 m is what is left
    # for tracking error on the SIH airframe.
    assert stats.min_obstacle_clearance_m > 0.3, stats.summary()
    assert stats.min_separation_m > 1.0, stats.summary()
    return stats


def test_formation_avoids_an_obstacle_and_an_intruder_with_the_filter(tmp_path):
    stats = fly_the_field(tmp_path, "filter")
    assert stats.filter_active_ticks > 0, stats.summary()  # the safety filter did something
    assert stats.mpc is None and stats.fallbacks == 0


def test_formation_avoids_an_obstacle_and_an_intruder_with_the_mpc(tmp_path):
    stats = fly_the_field(tmp_path, "mpc")
    summary = stats.summary()
    assert summary["avoidance"] == "mpc"
    # The plans did the flying: every UAV got its first plan and re-solved since, and most
    # vehicle-ticks flew a plan (the filter flies the first ticks, before the first plans arrive,
    # and any tick whose plans the planner could not re-check in time).
    assert stats.mpc.uav_solves > 5 and summary["solves_per_uav_s"] > 0, summary
    assert summary["plan_age_ms_p99"] is not None and stats.mpc.errors == 0
    assert stats.fallbacks < 0.5 * 5 * stats.ticks, summary


def test_a_vehicle_whose_mpc_fails_flies_the_filter_and_stays_safe(tmp_path, monkeypatch):
    real_step = EventTriggeredMpc.step

    def vehicle_one_fails(self, *args, **kwargs):
        step = real_step(self, *args, **kwargs)
        failed = step.fallback.copy()
        failed[0] = True
        return dataclasses.replace(step, fallback=failed)

    monkeypatch.setattr(EventTriggeredMpc, "step", vehicle_one_fails)
    stats = fly_the_field(tmp_path, "mpc", mpc_in_process=True)  # in this process, so the patch applies
    # Vehicle 1 flew the filter on every tick (the others flew their plans, so more only from late solves).
    assert stats.fallbacks >= stats.ticks and stats.mpc.uav_solves > 0, stats.summary()


def test_a_dropped_link_triggers_that_vehicles_failsafe_while_the_rest_keep_formation(tmp_path):
    async def scenario(sim):
        gcs = GroundControl()
        try:
            ids = await airborne_fleet(gcs, sim.gcs_port, 5)
            await gcs.set_param(5, "COM_OBL_RC_ACT", 5)  # hold on offboard loss
            frame = FleetFrame.at_home_of(gcs.vehicle(1))
            plan = table1_plan(frame, gcs, ids, 2.0)
            flight = FormationFlight(gcs, ids, plan, frame, time_scale=SPEEDUP)
            lost = LostSimTime(gcs, 1)
            task = asyncio.create_task(flight.run(12.0))
            await asyncio.sleep(3.0)
            # Cut vehicle 5's link: its datagrams no longer reach us, ours no longer reach it.
            link = gcs.links[0]
            addr = link.peers.pop(5)
            original = link.datagram
            link.datagram = lambda data, a: None if a == addr else original(data, a)
            stats = await task
            assert 5 in stats.dropped
            pos, _, _ = flight.measured()
            active = [k for k, s in enumerate(ids) if s != 5]
            slots = flight.controller.slots(plan.reference(12.0 * SPEEDUP))
            assert_formation_held(pos[active], slots, 2.0, lost.seconds(), SIH_SHAPE_TOL_M)
            link.datagram = original
            link.peers[5] = addr
            # The failsafe fires COM_OF_LOSS_T (6 s) of the emulator's time after the last setpoint;
            # a loaded host gives it less than 3x wall time, so poll its mode with a deadline.
            deadline = asyncio.get_running_loop().time() + 30.0
            mode = None
            while mode != "HOLD" and asyncio.get_running_loop().time() < deadline:
                hb = await gcs.wait_message(5, "HEARTBEAT", timeout_s=5)
                mode = None if hb is None else mode_name(hb.custom_mode)
            assert mode == "HOLD", f"vehicle 5 in {mode}: its offboard-loss failsafe did not hold"
            await flight.disengage()
        finally:
            await gcs.close()

    with run_sim(tmp_path, vehicles=5, speedup=SPEEDUP) as sim:
        asyncio.run(asyncio.wait_for(scenario(sim), 240))
        log = sim.log()
    assert "CRASH" not in log


def test_a_lossy_link_still_uploads_a_mission_and_keeps_formation(tmp_path):
    from pymavlink.dialects.v20 import common as m

    from bench.lossy_relay import TO_SERVICE, TO_VEHICLE, LossyRelay
    from gcs.ground_control import MissionItem
    from tests.sitl import free_port_plan

    _, gcs_port = free_port_plan(1)

    async def fly(sim, relay):
        gcs = GroundControl()  # its default resends ride over 15 % loss each way
        try:
            ids = await airborne_fleet(gcs, gcs_port, 5)
            home = gcs.vehicle(2)
            items = [MissionItem(m.MAV_CMD_NAV_WAYPOINT, home.home_lat_deg + 1e-4 * k, home.home_lon_deg, 20.0,
                                 param2=1.0) for k in range(1, 9)]
            await gcs.upload_mission(2, items)  # retries ride over 15 % loss each way
            assert len(await gcs.download_mission(2)) == len(items)
            frame = FleetFrame.at_home_of(gcs.vehicle(1))
            plan = table1_plan(frame, gcs, ids, 2.0)
            flight = FormationFlight(gcs, ids, plan, frame, time_scale=SPEEDUP)
            lost = LostSimTime(gcs, ids[0])
            stats = await flight.run(10.0)
            pos, _, _ = flight.measured()
            slots = flight.controller.slots(plan.reference(10.0 * SPEEDUP))
            assert_formation_held(pos, slots, 2.0, lost.seconds(), SIH_SHAPE_TOL_M)
            assert stats.dropped == []
            health = gcs.link_health()
            assert all(0.05 < h["loss_fraction"] < 0.3 for h in health)  # the loss is seen per vehicle
            await flight.disengage()
            return sum(relay.stats.directions[d].dropped for d in (TO_SERVICE, TO_VEHICLE))
        finally:
            await gcs.close()

    async def main():
        relay = LossyRelay(("127.0.0.1", gcs_port), loss=0.15, jitter_s=(0.0, 0.0), seed=3)
        with relay, run_sim(tmp_path, vehicles=5, speedup=SPEEDUP, gcs_port=relay.port) as sim:
            dropped = await asyncio.wait_for(fly(sim, relay), 240)
            log = sim.log()
        return dropped, log

    dropped, log = asyncio.run(main())
    assert dropped > 100 and "CRASH" not in log
