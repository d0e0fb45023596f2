"""`uavcluster gcs signing setup`: give the service's MAVLink 2 key to vehicles with SETUP_SIGNING.

Why an explicit command and not the service doing it by itself: SETUP_SIGNING carries the key in
clear, so anyone listening while it is sent can fly the fleet afterwards. The MAVLink signing
guide says to send it over a secure link only, and PX4's docs say to provision over a trusted
connection such as USB. So the key goes out only when an operator runs this, over a link they
chose (the bench network before a flight, not the radio in the field); the service never sends it.

PX4 takes an unsigned SETUP_SIGNING only while it has no key (trust on first use), so this sets
up new vehicles; a vehicle that already has another key keeps it (changing it needs a frame
signed with the old key). Afterwards each vehicle is checked with the key itself: it counts as
set up once the ground station, signing and believing only signed frames, hears it.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterable

from .errors import GcsError
from .ground_control import GroundControl
from .signing import setup_signing_message

SENDS = 3  # SETUP_SIGNING has no acknowledgement; a lost datagram is covered by sending again


async def provision(url: str, key: bytes, vehicles: int | list[int], timeout_s: float = 20.0,
                    allowed_vehicles: Iterable[int] | None = None) -> dict[int, bool]:
    """Send `key` to the vehicles heard on `url` (a count, or system ids), then report for each
    whether it now signs with the key."""
    plain = GroundControl(allowed_vehicles=allowed_vehicles)
    await plain.connect(url)  # unsigned: a vehicle without a key sends unsigned frames
    try:
        heard = await plain.wait_for_vehicles(vehicles, timeout_s, healthy=False)
        ids = [v.sysid for v in heard] if isinstance(vehicles, int) else list(vehicles)
        for _ in range(SENDS):
            for sysid in ids:
                plain.send(sysid, setup_signing_message(sysid, 1, key))
            await asyncio.sleep(0.2)
    finally:
        await plain.close()
    signed = GroundControl(allowed_vehicles=allowed_vehicles)
    await signed.connect(url, signing_key=key)
    try:
        with contextlib.suppress(GcsError):  # reported per vehicle below
            await signed.wait_for_vehicles(ids, timeout_s, healthy=False)
        known = {v.sysid for v in signed.vehicles()}
        return {sysid: sysid in known for sysid in ids}
    finally:
        await signed.close()
