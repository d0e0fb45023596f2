"""What FormationFlight avoids: map obstacles and ADS-B intruders merged without losing a field,
and intruders only while they share the cluster's heights."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.control.barrier import Obstacles
from gcs.control.consensus import Leader
from gcs.control.errors import ControlError
from gcs.control.formation import Formation
from gcs.formation_flight import FormationFlight, FormationPlan, within_vertical_band
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl

LAT, LON, ALT = 47.397742, 8.545594, 488.0
MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _feed(gcs: GroundControl, msg, sysid: int = 1, compid: int = 1) -> None:
    msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    gcs.state.handle("test", msg)


def _vehicle(gcs: GroundControl, sysid: int, north_m: float) -> None:
    _feed(gcs, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3),
          sysid)
    _feed(gcs, mavlink.MAVLink_home_position_message(int(LAT * 1e7), int(LON * 1e7), int(ALT * 1e3), 0, 0, 0,
                                                      [1, 0, 0, 0], 0, 0, 0), sysid)
    _feed(gcs, mavlink.MAVLink_local_position_ned_message(0, north_m, 0.0, -15.0, 0, 0, 0), sysid)


def _intruder(gcs: GroundControl, icao: int, alt_m: float, climb_mps: float = 0.0) -> None:
    _feed(gcs, mavlink.MAVLink_adsb_vehicle_message(icao, int(LAT * 1e7), int((LON + 0.0005) * 1e7), 1,
                                                     int(alt_m * 1e3), 9000, 400, int(climb_mps * 100),
                                                     b"INTR", 14, 1, 0x1FF, 0))  # relayed by vehicle 1, as PX4 does


def _flight(obstacles: Obstacles, n: int = 2) -> FormationFlight:
    gcs = GroundControl(clock=lambda: 100.0)  # no event loop here: the tracks' ages need a clock
    for k in range(n):
        _vehicle(gcs, k + 1, 5.0 * k)
    plan = FormationPlan(Formation.custom(np.array([[5.0 * k, 0.0] for k in range(n)]), "line"),
                         lambda t: Leader(np.zeros(3), np.zeros(3)), obstacles=obstacles, intruder_radius_m=2.0)
    return FormationFlight(gcs, list(range(1, n + 1)), plan, FleetFrame(LAT, LON, ALT))


def test_merge_keeps_every_field_of_every_part():
    a = Obstacles(np.array([[1.0, 2.0]]), np.array([3.0]), margin_m=1.0, radius_rate_mps=np.array([0.2]))
    b = Obstacles(np.array([[5.0, 6.0], [7.0, 8.0]]), np.array([1.0, 2.0]), vel_mps=np.array([[1.0, 0.0], [0, 2.0]]))
    m = Obstacles.merge([a, b])
    assert m.margin_m.tolist() == [1.0, 0.0, 0.0]
    assert m.radius_rate_mps.tolist() == [0.2, 0.0, 0.0]
    assert m.vel_mps.tolist() == [[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]
    c = Obstacles(np.array([[0.0, 0.0, 0.0]]), np.array([1.0]), z_min_m=np.array([-30.0]), z_max_m=np.array([0.0]))
    d = Obstacles(np.array([[4.0, 0.0, 0.0]]), np.array([1.0]))
    m3 = Obstacles.merge([c, d])
    assert m3.z_min_m.tolist() == [-30.0, -np.inf] and m3.z_max_m.tolist() == [0.0, np.inf]
    with pytest.raises(ControlError):
        Obstacles.merge([a, c])


def test_a_tracked_intruder_keeps_the_map_margin():
    # The regression: with any intruder tracked, the merged set used to drop the map's margin
    # (and growth rates), letting UAVs 1 m closer to every mapped obstacle.
    field = Obstacles(np.array([[40.0, 0.0], [60.0, 5.0]]), np.array([3.0, 2.0]), margin_m=1.0,
                      radius_rate_mps=np.array([0.0, 0.1]))
    flight = _flight(field)
    _intruder(flight.gcs, 7, ALT + 15.0)
    merged = flight.obstacles(np.array([-15.0, -15.0]))
    assert merged.count == 3
    assert merged.margin_m.tolist() == [1.0, 1.0, 0.0]
    assert merged.radius_rate_mps.tolist() == [0.0, 0.1, 0.0]
    assert merged.radius_m[2] == 2.0 and np.linalg.norm(merged.vel_mps[2]) == pytest.approx(4.0)


def test_traffic_far_above_the_cluster_is_not_an_obstacle():
    flight = _flight(Obstacles(np.array([[40.0, 0.0]]), np.array([3.0])))
    _intruder(flight.gcs, 7, ALT + 15.0 + 120.0)  # 120 m above the cluster's 15 m
    assert flight.obstacles(np.array([-15.0, -15.0])).count == 1
    _intruder(flight.gcs, 8, ALT + 15.0 + 4.0)  # 4 m above: inside the band
    assert flight.obstacles(np.array([-15.0, -15.0])).count == 2


def test_a_descending_intruder_counts_before_it_reaches_the_cluster():
    cluster = np.array([-15.0, -20.0])  # 15 and 20 m up
    # 60 m up and falling at 10 m/s: within 5 s it is 10 m up, inside the 10 m band.
    assert within_vertical_band(np.array([-60.0]), np.array([-10.0]), cluster, 10.0, 5.0).tolist() == [True]
    # The same height but climbing away: never near.
    assert within_vertical_band(np.array([-60.0]), np.array([10.0]), cluster, 10.0, 5.0).tolist() == [False]
    # 25 m below the lowest vehicle's band edge... at 1 m down (underground reads as below).
    assert within_vertical_band(np.array([16.0]), np.array([0.0]), cluster, 10.0, 5.0).tolist() == [False]


def test_intruder_tracks_are_moved_on_by_their_age_and_forgotten_when_silent():
    clock = {"t": 100.0}
    gcs = GroundControl(clock=lambda: clock["t"])
    for k in range(2):
        _vehicle(gcs, k + 1, 5.0 * k)
    plan = FormationPlan(Formation.custom(np.array([[0.0, 0.0], [5.0, 0.0]]), "line"),
                         lambda t: Leader(np.zeros(3), np.zeros(3)))
    flight = FormationFlight(gcs, [1, 2], plan, FleetFrame(LAT, LON, ALT), time_scale=2.0)
    _intruder(gcs, 7, ALT + 15.0)  # heading 90 deg (east) at 4 m/s
    east0 = flight.obstacles(np.array([-15.0])).pos_m[0, 1]
    clock["t"] += 0.25  # half a vehicle second at 2x
    moved = flight.obstacles(np.array([-15.0])).pos_m[0]
    assert moved[1] - east0 == pytest.approx(2.0, abs=1e-6) and moved[0] == pytest.approx(0.0, abs=0.05)
    clock["t"] += 5.0  # 10.5 vehicle seconds after the last report
    assert flight.obstacles(np.array([-15.0])) is None
