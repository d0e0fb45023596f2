"""Several MAVLink networks in one ground station, and the one place their ids are mapped.

MAVLink system ids stop at 255 (PX4 takes 1-250 as MAV_SYS_ID), so a fleet larger than that runs
on several networks: separate links (ports, radios), each with its own system ids. As Skybrush
does, every network has an id offset and a vehicle's id in the service (API, CLI, WebSocket,
database) is

    vehicle id = sysid_offset + the vehicle's own system id on its network

Each network is its own link with its own allow-list (system ids on that network), signing key,
heartbeat rate and tlog. The link maps ids at its boundary (gcs.links): a received frame's
source system becomes the vehicle id before anything above the link sees it, and a sent frame
addressed to a vehicle id goes out on that vehicle's network with its own system id as
target_system. A frame on network B that claims system id 1 is therefore vehicle
offset_B + 1, never network A's vehicle 1.

    --network NAME=URL[,sysid_offset=N][,allow=IDS][,signing_key_file=PATH][,heartbeat_hz=X][,tlog=PATH]
                      [,streams=PROFILE]

IDS is the allow-list's form ('1-200', or '1-5,8': parts after allow= without '=' extend it).
PROFILE names the telemetry rates asked of every vehicle (gcs.stream_watch.STREAM_PROFILES): `px4`
(the default) leaves PX4's own, `lean` asks for what this station reads, for networks of a
hundred vehicles or more.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from .stream_watch import STREAM_PROFILES
from .trust import format_vehicle_ids, parse_vehicle_ids

MAX_SYSID = 255  # one byte on the wire
# Vehicle ids are bounded so the API can bound them: 40 networks of 250 vehicles.
MAX_VEHICLE_ID = 10_000
MAX_SYSID_OFFSET = MAX_VEHICLE_ID - 250
DEFAULT_HEARTBEAT_HZ = 1.0  # QGroundControl's; PX4's data-link-loss failsafe waits COM_DL_LOSS_T (10 s)
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_OPTIONS = ("sysid_offset", "allow", "signing_key_file", "heartbeat_hz", "tlog", "streams")


class NetworkError(ValueError):
    """A --network specification, or a set of networks, that cannot work; the message says why."""


def vehicle_id(sysid_offset: int, sysid: int) -> int:
    """The service-wide id of system `sysid` on a network with that offset."""
    return sysid_offset + sysid


def network_sysid(sysid_offset: int, vehicle: int) -> int | None:
    """The system id on its network of a vehicle id (None if no byte on the wire can carry it)."""
    sysid = vehicle - sysid_offset
    return sysid if 1 <= sysid <= MAX_SYSID else None


@dataclass(frozen=True)
class NetworkSpec:
    """One network as configured: its name, link URL, offset, allow-list and per-network settings."""

    name: str
    url: str
    sysid_offset: int = 0
    allowed: frozenset[int] | None = None  # system ids on this network; None: the service's --allow-vehicles
    signing_key_file: str | None = None
    heartbeat_hz: float = DEFAULT_HEARTBEAT_HZ
    tlog: str | None = None
    streams: str = "px4"  # a gcs.stream_watch.STREAM_PROFILES name

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise NetworkError(f"network name {self.name!r}: use 1-32 letters, digits, '_' or '-'")
        if not 0 <= self.sysid_offset <= MAX_SYSID_OFFSET:
            raise NetworkError(f"network {self.name}: sysid_offset {self.sysid_offset} is outside 0-{MAX_SYSID_OFFSET}")
        if not 0.2 <= self.heartbeat_hz <= 50.0:
            raise NetworkError(f"network {self.name}: heartbeat_hz {self.heartbeat_hz:g} is outside 0.2-50"
                               " (PX4's link-loss failsafe needs a heartbeat every few seconds)")
        if self.streams not in STREAM_PROFILES:
            raise NetworkError(f"network {self.name}: streams={self.streams!r} is not a stream profile"
                               f" ({', '.join(STREAM_PROFILES)})")

    @classmethod
    def parse(cls, text: str) -> NetworkSpec:
        """From NAME=URL[,sysid_offset=N][,allow=IDS][,signing_key_file=PATH][,heartbeat_hz=X][,tlog=PATH]
        [,streams=PROFILE]."""
        name, sep, rest = text.strip().partition("=")
        if not sep or not rest:
            raise NetworkError(f"--network wants NAME=URL[,sysid_offset=N,...], got {text!r}")
        url, *parts = rest.split(",")
        options: dict[str, str] = {}
        last = None
        for part in parts:
            key, eq, value = part.partition("=")
            key = key.strip()
            if not eq:
                if last == "allow" and part.strip():
                    options["allow"] += "," + part.strip()
                    continue
                raise NetworkError(f"network {name}: {part!r} is not KEY=VALUE ({', '.join(_OPTIONS)})")
            if key not in _OPTIONS:
                raise NetworkError(f"network {name}: unknown option {key!r} (known: {', '.join(_OPTIONS)})")
            if key in options:
                raise NetworkError(f"network {name}: {key} given twice")
            options[key] = value.strip()
            last = key
        try:
            offset = int(options.get("sysid_offset", "0"))
            heartbeat = float(options.get("heartbeat_hz", DEFAULT_HEARTBEAT_HZ))
        except ValueError as exc:
            raise NetworkError(f"network {name}: {exc}") from None
        allowed = None
        if "allow" in options:
            try:
                allowed = parse_vehicle_ids(options["allow"])
            except ValueError as exc:
                raise NetworkError(f"network {name}: {exc}") from None
        return cls(name.strip(), url.strip(), offset, allowed, options.get("signing_key_file") or None, heartbeat,
                   options.get("tlog") or None, options.get("streams") or "px4")

    def with_default_allowed(self, allowed: Iterable[int]) -> NetworkSpec:
        if self.allowed is not None:
            return self
        return dataclasses.replace(self, allowed=frozenset(allowed))

    def vehicle_ids(self) -> frozenset[int]:
        """The vehicle ids this network's allow-list maps to."""
        return frozenset(vehicle_id(self.sysid_offset, s) for s in (self.allowed or ()))

    def describe(self) -> str:
        ids = self.vehicle_ids()
        span = f"vehicles {format_vehicle_ids(ids)}" if ids else "no vehicles"
        return f"{self.name} ({self.url}, sysid_offset {self.sysid_offset}: {span})"


def check_networks(specs: list[NetworkSpec]) -> None:
    """Names unique, every allow-list set and every vehicle id on exactly one network (NetworkError)."""
    seen_names: set[str] = set()
    owner: dict[int, NetworkSpec] = {}
    for spec in specs:
        if spec.name in seen_names:
            raise NetworkError(f"two networks are named {spec.name!r}")
        seen_names.add(spec.name)
        if spec.allowed is None:
            raise NetworkError(f"network {spec.name} has no allow-list")
        over = [s for s in spec.allowed if vehicle_id(spec.sysid_offset, s) > MAX_VEHICLE_ID]
        if over:
            raise NetworkError(f"network {spec.name}: sysid {over[0]} + offset {spec.sysid_offset} is above the "
                               f"largest vehicle id {MAX_VEHICLE_ID}")
        for vid in sorted(spec.vehicle_ids()):
            other = owner.get(vid)
            if other is not None:
                raise NetworkError(
                    f"networks {other.name} and {spec.name} both map vehicle id {vid} ({other.name}: sysid "
                    f"{vid - other.sysid_offset}, {spec.name}: sysid {vid - spec.sysid_offset}); give them "
                    f"sysid_offsets at least as far apart as their largest system id")
            owner[vid] = spec
    urls = [s.url for s in specs if s.url.startswith(("udpin", "udp:"))]
    if len(set(urls)) != len(urls):
        raise NetworkError("two networks listen on the same URL: each network needs its own port")


def read_signing_key(spec: NetworkSpec) -> bytes | None:
    """The network's key from its signing_key_file (created with mode 0600 if missing), else None."""
    if spec.signing_key_file is None:
        return None
    from .signing import load_or_create_key_file

    return load_or_create_key_file(Path(spec.signing_key_file))


def networks_from_flags(connect: list[str] | None, networks: list[NetworkSpec] | None,
                        allowed: Iterable[int]) -> list[NetworkSpec]:
    """The service's networks from `serve` flags: [] without --network (each --connect URL is a link
    of the one network, as before); with it, every --connect URL is a network of its own too
    (link0, link1, ... at offset 0). A network without allow= takes `allowed` (--allow-vehicles).
    Checked with check_networks (NetworkError)."""
    if not networks:
        return []
    allowed = frozenset(allowed)
    specs = [NetworkSpec(f"link{k}", url, 0, allowed) for k, url in enumerate(connect or [])]
    specs += [spec.with_default_allowed(allowed) for spec in networks]
    check_networks(specs)
    return specs
