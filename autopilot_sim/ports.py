"""The emulator's UDP port scheme, and finding a free block of ports for tests and benchmarks."""

from __future__ import annotations

import random
import socket

API_PORT_BASE = 14540
GCS_PORT = 14550
PX4_API_PORTS = 10  # PX4 SITL gives distinct API ports to its first ten instances
# Local ports PX4 SITL instance k binds (init.d-posix/px4-rc.mavlink): GCS link 18570+k,
# offboard link 14580+k.
PX4_LOCAL_PORT_BASE = (18570, 14580)


def api_port(k: int, base: int = API_PORT_BASE) -> int:
    """Offboard/API port of vehicle k: base+k for the first ten (PX4's), then base+10+k.

    The jump keeps vehicles 10 and up clear of base+10 (14550, the GCS port by default):
    vehicle 10 talks to 14560, vehicle 11 to 14561, and so on.
    """
    return base + k if k < PX4_API_PORTS else base + PX4_API_PORTS + k


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port_plan(vehicles: int, rng: random.Random | None = None) -> tuple[int, int]:
    """(api_port_base, gcs_port) with every port of the plan free now.

    Random, so concurrent test runs and benchmarks pick different blocks.
    """
    rng = rng or random.Random()
    span = api_port(max(vehicles - 1, 0), 0) + 1
    for _ in range(500):
        base = rng.randrange(20000, 60000 - span, 10)
        gcs = base + PX4_API_PORTS
        ports = [api_port(k, base) for k in range(vehicles)] + [gcs]
        if all(_udp_free(p) for p in ports):
            return base, gcs
    raise OSError("no free block of UDP ports found")


def free_local_port_plan(vehicles: int, rng: random.Random | None = None) -> tuple[int, int]:
    """(gcs_local_base, api_local_base) for SimServer(local_port_base=...), all free now."""
    rng = rng or random.Random()
    for _ in range(500):
        gcs = rng.randrange(20000, 60000 - 2 * vehicles - 10, 10)
        api = gcs + vehicles + 10 - vehicles % 10
        if all(_udp_free(p) for k in range(vehicles) for p in (gcs + k, api + k)):
            return gcs, api
    raise OSError("no free block of UDP ports found")
