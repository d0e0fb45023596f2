"""Conformance with an independent client: MAVSDK 4.x flies emulator processes over UDP exactly as a
user flies PX4 SITL (connect, health, arm, takeoff, offboard, mission, RTL, land, disarm)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
from contextlib import aclosing

import pytest

from tests.sitl import run_sim

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.sitl
SPEEDUP = 5.0
EARTH_M_PER_DEG = 111_320.0


async def wait_for(stream_factory, predicate, timeout_s: float, what: str):
    async def _wait():
        async with aclosing(stream_factory()) as gen:
            async for value in gen:
                if predicate(value):
                    return value
        return None

    try:
        return await asyncio.wait_for(_wait(), timeout_s)
    except TimeoutError as exc:
        raise AssertionError(f"timed out waiting for {what}") from exc


async def discover(mav: Mavsdk, sysids: set[int], timeout_s: float = 20.0) -> dict:
    async def _find():
        while True:
            found = {}
            for s in await mav.get_systems():
                if await s.has_autopilot():
                    found[await s.get_system_id()] = s
            if sysids <= set(found):
                return found
            await asyncio.sleep(0.2)

    return await asyncio.wait_for(_find(), timeout_s)


async def fly_like_a_user(system, sysid: int) -> dict:
    """The PX4 SITL user story (each step asserted from MAVSDK's own telemetry), with the plugins
    destroyed here, before Mavsdk is: left to garbage collection, a plugin's __del__ can run in an
    executor thread after Mavsdk.destroy() has freed what the plugin's handle points into, and the
    native library aborts the process (seen once in a full run, in the three-vehicle test)."""
    plugins = [TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), MissionAsync(system),
               ParamAsync(system)]
    try:
        return await _user_story(sysid, *plugins)
    finally:
        for plugin in plugins:
            plugin.destroy()  # idempotent: the later __del__ does nothing


async def _user_story(sysid: int, tel, action, offboard, mission, param) -> dict:

    health = await wait_for(tel.subscribe_health,
                            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_local_position_ok
                            and h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
                            and h.is_magnetometer_calibration_ok and h.is_armable, 30, "health all OK")
    assert health.is_armable
    home = await wait_for(tel.subscribe_home, lambda h: not math.isnan(h.latitude_deg), 10, "home")

    await action.set_takeoff_altitude(10.0)
    assert abs(await action.get_takeoff_altitude() - 10.0) < 1e-6
    # Each vehicle flies its mission and returns on its own altitude layer: their missions have the
    # same shape 4 m apart, so at one altitude they would follow each other along the same legs.
    layer_m = 15.0 + 4.0 * (sysid - 1)
    await param.set_param_float("RTL_RETURN_ALT", layer_m)
    await param.set_param_float("MPC_XY_CRUISE", 6.0)
    # MAVSDK streams offboard setpoints on wall time; at 5x, PX4's default 1 s loss timeout is 0.2 s
    # of wall, so a short stall of the test process would fail the vehicle out of OFFBOARD.
    # 10 s of sim is 2 s of wall.
    await param.set_param_float("COM_OF_LOSS_T", 10.0)

    await action.arm()
    await wait_for(tel.subscribe_armed, bool, 10, "armed")
    await action.takeoff()
    await wait_for(tel.subscribe_position, lambda p: p.relative_altitude_m > 9.2, 60, "10 m altitude")
    await wait_for(tel.subscribe_in_air, bool, 10, "in air")
    await wait_for(tel.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 30, "hold after takeoff")

    # Offboard position, then velocity, as MAVSDK users do it: setpoint first, then start.
    await offboard.set_position_ned(PositionNedYaw(12.0, 6.0, -12.0, 30.0))
    await offboard.start()
    await wait_for(tel.subscribe_flight_mode, lambda m: m == FlightMode.OFFBOARD, 10, "offboard mode")
    pv = await wait_for(
        tel.subscribe_position_velocity_ned,
        lambda pv: math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), (12, 6, -12)) < 0.5,
        60, "offboard position setpoint reached")
    attitude = await tel.attitude_euler()
    assert abs(attitude.yaw_deg - 30.0) < 5.0
    await offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
    vel = await wait_for(tel.subscribe_velocity_ned,
                         lambda v: abs(v.north_m_s - 2.0) < 0.2 and abs(v.east_m_s + 1.0) < 0.2, 30,
                         "offboard velocity setpoint reached")
    await offboard.stop()
    await wait_for(tel.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 10, "hold after offboard")

    # A mission of four waypoints around this vehicle's own home, flown to completion.
    offsets = [(30.0, 0.0), (30.0, 25.0), (0.0, 25.0), (-10.0, 10.0)]
    items = []
    for dn, de in offsets:
        lat = home.latitude_deg + dn / EARTH_M_PER_DEG
        lon = home.longitude_deg + de / (EARTH_M_PER_DEG * math.cos(math.radians(home.latitude_deg)))
        items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=layer_m, speed_m_s=6.0,
                                 is_fly_through=True, acceptance_radius_m=2.0))
    await mission.set_return_to_launch_after_mission(False)
    await mission.upload_mission(MissionPlan(items))
    downloaded = await mission.download_mission()
    assert len(downloaded.mission_items) == len(items)
    for up, down in zip(items, downloaded.mission_items, strict=True):
        assert abs(up.latitude_deg - down.latitude_deg) < 1e-6
        assert abs(up.relative_altitude_m - down.relative_altitude_m) < 1e-3
    await mission.start_mission()
    await wait_for(tel.subscribe_flight_mode, lambda m: m == FlightMode.MISSION, 10, "mission mode")

    async def finished():
        while not await mission.is_mission_finished():
            await asyncio.sleep(0.2)
        return True

    await asyncio.wait_for(finished(), 90)
    progress = await mission.mission_progress()
    assert progress.total == len(items)
    last = await tel.position()
    dn, de = offsets[-1]
    east_m = (last.longitude_deg - home.longitude_deg) * EARTH_M_PER_DEG * math.cos(math.radians(home.latitude_deg))
    north_m = (last.latitude_deg - home.latitude_deg) * EARTH_M_PER_DEG
    assert math.hypot(north_m - dn, east_m - de) < 3.0

    # Return, land and auto-disarm.
    await action.return_to_launch()
    await wait_for(tel.subscribe_flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 10, "RTL mode")
    await wait_for(tel.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 120, "landed")
    await wait_for(tel.subscribe_armed, lambda a: not a, 30, "auto-disarm after landing")
    final = await tel.position()
    east_m = (final.longitude_deg - home.longitude_deg) * EARTH_M_PER_DEG * math.cos(math.radians(home.latitude_deg))
    north_m = (final.latitude_deg - home.latitude_deg) * EARTH_M_PER_DEG
    return {"sysid": sysid, "home_error_m": math.hypot(north_m, east_m), "velocity": vel, "pv": pv}


async def _fly_fleet(sim, count: int) -> list[dict]:
    asyncio.get_running_loop().set_default_executor(concurrent.futures.ThreadPoolExecutor(32))
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        for k in range(count):
            await mav.add_any_connection(f"udpin://0.0.0.0:{sim.api_port(k)}")
        systems = await discover(mav, set(range(1, count + 1)))
        return await asyncio.gather(*(fly_like_a_user(systems[k], k) for k in range(1, count + 1)))


def test_mavsdk_flies_one_vehicle(tmp_path):
    with run_sim(tmp_path, vehicles=1, speedup=SPEEDUP) as sim:
        results = asyncio.run(asyncio.wait_for(_fly_fleet(sim, 1), 300))
        assert "Traceback" not in sim.log()
    assert results[0]["home_error_m"] < 1.5


def test_mavsdk_flies_three_vehicles_on_their_own_ports(tmp_path):
    with run_sim(tmp_path, vehicles=3, speedup=SPEEDUP) as sim:
        results = asyncio.run(asyncio.wait_for(_fly_fleet(sim, 3), 300))
        log = sim.log()
    assert "Traceback" not in log and "CRASH" not in log
    assert sorted(r["sysid"] for r in results) == [1, 2, 3]
    assert all(r["home_error_m"] < 1.5 for r in results)
