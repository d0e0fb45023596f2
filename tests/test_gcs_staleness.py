"""FormationFlight's rule for dropping silent vehicles (gcs.formation_flight.stale_vehicles)."""

from __future__ import annotations

import numpy as np

from gcs.formation_flight import FLEET_SILENCE_S, STALE_S, stale_vehicles

ACTIVE = np.array([True, True, True, False])


def test_one_silent_vehicle_is_dropped_after_stale_s() -> None:
    now = 100.0
    seen = np.array([now - 0.1, now - STALE_S - 0.2, now - 0.05, now - 50.0])
    assert stale_vehicles(now, seen, ACTIVE, loop_gap_s=0.1).tolist() == [False, True, False, False]
    seen[1] = now - STALE_S + 0.2  # still within the limit
    assert not stale_vehicles(now, seen, ACTIVE, loop_gap_s=0.1).any()


def test_a_stalled_loop_drops_nobody_that_tick() -> None:
    now = 100.0
    seen = np.array([now - 1.5, now - 1.6, now - 1.4, now - 50.0])
    assert not stale_vehicles(now, seen, ACTIVE, loop_gap_s=1.3).any()
    # The next, normal tick judges them again: all silent together -> still waiting ...
    assert not stale_vehicles(now, seen, ACTIVE, loop_gap_s=0.1).any()
    # ... until the whole fleet has been silent longer than FLEET_SILENCE_S.
    late = now + FLEET_SILENCE_S
    assert stale_vehicles(late, seen, ACTIVE, loop_gap_s=0.1).tolist() == [True, True, True, False]


def test_inactive_vehicles_are_never_reported() -> None:
    seen = np.full(4, 0.0)
    assert not stale_vehicles(100.0, seen, np.zeros(4, dtype=bool), loop_gap_s=0.0).any()
