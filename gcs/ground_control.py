"""The ground station's Python API: links, fleet state, commands, parameters, missions, groups.

    gcs = GroundControl()
    await gcs.connect("udpin://0.0.0.0:14550")
    await gcs.wait_for_vehicles(5)
    outcomes = await gcs.group([1, 2, 3], "arm")

Commands follow the MAVLink command protocol (COMMAND_ACK, MAV_RESULT_IN_PROGRESS, resend
with an incremented confirmation); missions the mission protocol; parameters PX4's bytewise
encoding. One vehicle failing never stalls the others in a group command.

Several MAVLink networks (gcs.networks): `add_network(NetworkSpec.parse("b=udpin://0.0.0.0:14551,
sysid_offset=100,allow=1-5"))`; every method here takes the vehicle id (offset + system id), and
each link maps it to its own system id on the wire, so groups and missions may span networks.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from .errors import CommandError, GcsError, MissionTransferError, UnknownVehicle
from .links import LinkUrl, MavlinkLink
from .networks import NetworkSpec, read_signing_key
from .parameters import AUTOPILOT, Parameters
from .px4 import mode_numbers
from .state import FleetState, VehicleState
from .stream_watch import StreamWatch, stream_profile
from .tlog import TlogWriter
from .trust import SenderTrust
from .upload_checks import check_items

M = mavlink
log = logging.getLogger("gcs")
FORCE_MAGIC = 21196
# PX4 refuses to arm in these navigation states; the GCS switches to HOLD first.
NO_ARM_MODES = frozenset({"RTL", "LAND", "PRECLAND"})
ARM_SETTLE_S = 10.0  # how long an arm refused "for now" is retried
# Every one-shot exchange (command, parameter, mission transfer step) is resent until answered.
# A lossy link drops a round trip with 1-(1-p)^2: 51 % at 30 % loss each way, so one attempt in
# two fails and 15 attempts all fail with 0.51^15 = 4e-5. Each attempt waits a little longer
# than a radio link's round trip (0-100 ms of jitter each way here, PX4 SITL answers within a
# frame); a late answer still completes the exchange, and resends are idempotent on PX4.
EXCHANGE_TIMEOUT_S = 0.35
# Mission uploads on a lossy, reordering link. PX4 takes only the item it asked for and re-asks after
# 0.25 s of silence; it answers a count that arrives after item 0 ("WPM: REJ. CMD: Busy"), and an item
# that arrives after the transfer ended ("IGN MISSION_ITEM: No transfer"), with MAV_MISSION_ERROR and a
# critical STATUSTEXT, and the first of those ends the upload. So no copy is ever in flight behind the
# one PX4 acts on: an item goes out at most once per ITEM_GUARD_S (longer than a one-way trip), item 0
# waits until a resent count has landed, and a silence resends only the count (no request yet) or the
# last item (PX4 acknowledges that one again); any other item PX4 asks for again itself.
ITEM_GUARD_S = 0.15
EXCHANGE_ATTEMPTS = 15


# SET_POSITION_TARGET_LOCAL_NED's payload in wire order: time_boot_ms, x y z, vx vy vz, afx afy afz, yaw,
# yaw_rate, type_mask, target_system, target_component, coordinate_frame.
_SETPOINT = struct.Struct(M.MAVLink_set_position_target_local_ned_message.unpacker.format)
_SETPOINT_CRC_EXTRA = M.MAVLink_set_position_target_local_ned_message.crc_extra


def rtl_layer_m(k: int, base_alt_m: float, layer_m: float = 5.0) -> float:
    """Return altitude of the k-th vehicle of a cluster RTL from base_alt_m (the highest vehicle's
    altitude, or a floor above the obstacles): 3 m above it, then one layer per vehicle."""
    return float(math.ceil(base_alt_m) + 3.0 + k * layer_m)


def _degE7(deg: float) -> int:
    """Degrees to the wire's degE7; no position (NaN) is 0, as PX4 reads it (e.g. a takeoff 'here')."""
    return 0 if math.isnan(deg) else int(round(deg * 1e7))


@dataclass(frozen=True)
class MissionItem:
    """A MISSION_ITEM_INT as the GCS builds it (lat/lon in degrees here, degE7 on the wire)."""

    command: int
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = math.nan  # relative to home with the default frame
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = math.nan
    frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    autocontinue: int = 1

    def wire(self, seq: int, target: int, mission_type: int) -> M.MAVLink_message:
        return M.MAVLink_mission_item_int_message(
            target, 1, seq, self.frame, self.command, int(seq == 0), self.autocontinue, self.param1, self.param2,
            self.param3, self.param4, _degE7(self.lat_deg), _degE7(self.lon_deg), self.alt_m, mission_type)

    @classmethod
    def from_wire(cls, m) -> MissionItem:
        return cls(m.command, m.x / 1e7, m.y / 1e7, m.z, m.param1, m.param2, m.param3, m.param4, m.frame,
                   m.autocontinue)


@dataclass(frozen=True)
class Outcome:
    """Per-vehicle result of a group command."""

    sysid: int
    ok: bool
    error: str | None = None
    result: int | None = None


class _Waiter:
    __slots__ = ("sysid", "types", "cond", "future", "component")

    def __init__(self, sysid: int, types: frozenset[str], cond, future: asyncio.Future, component: int | None):
        self.sysid, self.types, self.cond, self.future, self.component = sysid, types, cond, future, component


class GroundControl:
    def __init__(self, heartbeat_hz: float = 1.0, clock: Callable[[], float] | None = None,
                 allowed_vehicles: Iterable[int] | None = None):
        """allowed_vehicles: the system ids that may become vehicles (None: any of 1-254, each still
        bound to the sender it was first heard from; see gcs.trust)."""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._clock = clock
        self.links: list[MavlinkLink] = []
        self.state = FleetState(self.now)
        self.trust = SenderTrust(self.now, allowed_vehicles)
        # Pending expect()s by (vehicle id, message type); vehicle 0: any. Looked up per message, so
        # a thousand outstanding commands cost nothing on the 10,000 frames a second of a big fleet.
        self._waiters: dict[tuple[int, str], list[_Waiter]] = {}
        self._heartbeat_hz = heartbeat_hz
        self._tasks: list[asyncio.Task] = []
        self._tlogs: list[TlogWriter] = []
        self.command_timeout_s = EXCHANGE_TIMEOUT_S
        self.command_retries = EXCHANGE_ATTEMPTS - 1
        self.mission_timeout_s = EXCHANGE_TIMEOUT_S
        self.mission_retries = EXCHANGE_ATTEMPTS - 1
        self.params = Parameters(self)
        self.streams = StreamWatch()  # position streams switched off by a peer are asked for again

    def now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return (self._loop or asyncio.get_event_loop()).time()

    # -- links -------------------------------------------------------------------------------------
    async def connect(self, url: str, name: str | None = None, signing_key: bytes | None = None,
                      tlog_path: str | Path | None = None, sysid_offset: int = 0,
                      allowed: Iterable[int] | None = None, heartbeat_hz: float | None = None,
                      streams: str = "px4") -> MavlinkLink:
        """Open a link. allowed: the system ids on it that may become vehicles (its own allow-list,
        as vehicle ids offset + sysid; None: the ground station's allowed_vehicles). streams: the
        telemetry profile asked of its vehicles (gcs.stream_watch.STREAM_PROFILES)."""
        self._loop = asyncio.get_running_loop()
        name = name or url
        if any(lk.name == name for lk in self.links):
            raise GcsError(f"a link named {name!r} is already open")
        link = MavlinkLink(LinkUrl.parse(url), self._on_message, name=name, signing_key=signing_key,
                           sysid_offset=sysid_offset, heartbeat_hz=heartbeat_hz or self._heartbeat_hz,
                           stream_rates=dict(stream_profile(streams)))
        if tlog_path is not None:
            link.tlog = TlogWriter(tlog_path)
        if allowed is not None:  # before the first datagram can arrive
            self.trust.allow_on(link.name, (sysid_offset + s for s in allowed))
        try:
            await link.open()
        except BaseException:
            self.trust.allowed_by_link.pop(link.name, None)
            if link.tlog is not None:
                link.tlog.close()
            raise
        if link.tlog is not None:
            self._tlogs.append(link.tlog)
        self.links.append(link)
        self._tasks.append(asyncio.create_task(self._heartbeats(link)))
        if len(self.links) == 1:
            self._tasks.append(asyncio.create_task(self._repair_streams()))
        return link

    async def add_network(self, spec: NetworkSpec, signing_key: bytes | None = None) -> MavlinkLink:
        """One MAVLink network: its link, offset, allow-list, heartbeat and tlog; its signing key from
        spec.signing_key_file, else `signing_key`. Check a set of specs with check_networks first."""
        key = read_signing_key(spec) or signing_key
        return await self.connect(spec.url, name=spec.name, signing_key=key, tlog_path=spec.tlog,
                                  sysid_offset=spec.sysid_offset, allowed=spec.allowed,
                                  heartbeat_hz=spec.heartbeat_hz, streams=spec.streams)

    def network_of(self, sysid: int) -> MavlinkLink | None:
        """The link whose allow-list carries this vehicle id (None when no link has its own list)."""
        for link in self.links:
            ids = self.trust.allowed_by_link.get(link.name)
            if ids is not None and sysid in ids:
                return link
        return None

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        for link in self.links:
            link.close()
        for w in self._tlogs:
            w.close()
        self.links.clear()
        for waiting in self._waiters.values():
            for w in waiting:
                if not w.future.done():
                    w.future.cancel()
        self._waiters.clear()

    async def _heartbeats(self, link: MavlinkLink) -> None:
        """The ground station's HEARTBEAT on one link at that network's rate (PX4's link-loss failsafe
        watches it per link)."""
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3)
        while True:
            link.send(0, hb)
            if link.tlog is not None:
                link.tlog.flush()
            await asyncio.sleep(1.0 / link.heartbeat_hz)

    async def _repair_streams(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            for ask in self.streams.due(self.now()):
                if ask.stopped:
                    log.warning("vehicle %d: message %d stopped while its heartbeat goes on (a SET_MESSAGE_INTERVAL "
                                "from another peer?): asking for it again at %.1f Hz", ask.vehicle, ask.msgid, ask.hz)
                self._tasks.append(asyncio.create_task(self._ask_stream(ask.vehicle, ask.msgid, ask.hz)))
            self._tasks = [t for t in self._tasks if not t.done()]
            self._forget_finished_waiters()

    async def _ask_stream(self, vehicle: int, msgid: int, hz: float) -> None:
        # One attempt: the watch itself asks again RETRY_S later if the rate did not change.
        interval = -1 if hz <= 0 else int(1e6 / hz)
        try:
            await self.command(vehicle, M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, interval, retries=0)
        except GcsError as exc:
            log.debug("vehicle %d: message %d not asked for at %.1f Hz (%s)", vehicle, msgid, hz, exc)

    def _on_message(self, link: MavlinkLink, msg, addr) -> bool:
        """One parsed frame from a link; False if it was dropped (counted in self.trust.dropped):
        from a sender not believed for its system id, or with implausible values."""
        if self.trust.admit(link.name, addr, msg) is not None:
            return False
        problem = self.state.handle(link.name, msg, link.sysid_offset)
        if problem is not None:
            self.trust.drop(problem, msg, link.name)
            return False
        if msg.get_srcComponent() == AUTOPILOT:  # the source system is already the vehicle id (gcs.links)
            vehicle, kind = msg.get_srcSystem(), msg.get_type()
            if kind == "HEARTBEAT" and link.stream_rates and vehicle not in self.streams.heartbeats:
                for name, hz in link.stream_rates.items():  # first heard: the network's stream profile
                    self.streams.want(vehicle, name, hz)
            self.streams.observe(vehicle, kind, self.now())
        if self._waiters:
            self._resolve_waiters(msg)
        return True

    def _resolve_waiters(self, msg) -> None:
        sysid, kind, compid = msg.get_srcSystem(), msg.get_type(), msg.get_srcComponent()
        for key in ((sysid, kind), (0, kind)):
            waiting = self._waiters.get(key)
            if not waiting:
                continue
            left = []
            for w in waiting:
                if w.future.done():
                    continue
                if (w.component is None or w.component == compid) and (w.cond is None or w.cond(msg)):
                    w.future.set_result(msg)
                else:
                    left.append(w)
            if left:
                self._waiters[key] = left
            else:
                del self._waiters[key]

    def _forget_finished_waiters(self) -> None:
        """Drop the expect()s that timed out (their vehicle may never send that message)."""
        for key in list(self._waiters):
            left = [w for w in self._waiters[key] if not w.future.done()]
            if left:
                self._waiters[key] = left
            else:
                del self._waiters[key]

    def _link_for(self, sysid: int) -> MavlinkLink:
        v = self.state.vehicle(sysid)
        if v is not None:
            for link in self.links:
                if link.name == v.link:
                    return link
        link = self.network_of(sysid)
        if link is not None:
            return link
        for link in self.links:
            if link.name not in self.trust.allowed_by_link and link.knows(sysid):
                return link
        raise UnknownVehicle(sysid)

    def send(self, sysid: int, msg) -> None:
        self._link_for(sysid).send(sysid, msg)

    def expect(self, sysid: int, types: str | Iterable[str], cond=None, component: int | None = AUTOPILOT
               ) -> asyncio.Future:
        """A future for the next matching message from that component (None: any component of the
        system); create it before sending the request."""
        fut = asyncio.get_running_loop().create_future()
        kinds = frozenset([types] if isinstance(types, str) else types)
        w = _Waiter(sysid, kinds, cond, fut, component)
        for kind in kinds:
            self._waiters.setdefault((sysid, kind), []).append(w)
        return fut

    async def wait_message(self, sysid: int, types, cond=None, timeout_s: float = 5.0):
        fut = self.expect(sysid, types, cond)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None

    # -- fleet -------------------------------------------------------------------------------------
    def vehicles(self) -> list[VehicleState]:
        return sorted(self.state.vehicles.values(), key=lambda v: v.sysid)

    def vehicle(self, sysid: int) -> VehicleState:
        v = self.state.vehicle(sysid)
        if v is None:
            raise UnknownVehicle(sysid)
        return v

    async def wait_for_vehicles(self, count: int | Iterable[int], timeout_s: float = 15.0,
                                healthy: bool = True) -> list[VehicleState]:
        wanted = None if isinstance(count, int) else set(count)

        def ready() -> list[VehicleState]:
            vs = [v for v in self.vehicles() if (not healthy or (v.healthy and not math.isnan(v.home_lat_deg)))]
            if wanted is not None:
                vs = [v for v in vs if v.sysid in wanted]
                return vs if len(vs) == len(wanted) else []
            return vs if len(vs) >= count else []

        deadline = self.now() + timeout_s
        while self.now() < deadline:
            vs = ready()
            if vs:
                return vs
            await asyncio.sleep(0.05)
        raise GcsError(f"vehicles not ready after {timeout_s} s: have {[v.sysid for v in self.vehicles()]}")

    async def wait_for_streams(self, sysids: Iterable[int], timeout_s: float = 30.0) -> None:
        """Until every stream these vehicles' networks set a rate for (a stream profile, or
        set_message_rate) arrives at about that rate (GcsError naming the others when time runs out).
        On a big fleet, commands wait for this: the default 50 Hz streams drown their acknowledgements."""
        ids = list(sysids)
        deadline = self.now() + timeout_s
        while unsettled := [s for s in ids if not self.streams.settled(s)]:
            if self.now() > deadline:
                raise GcsError(f"{len(unsettled)} vehicle(s) still send faster than asked after {timeout_s:.0f} s,"
                               f" e.g. {unsettled[:5]}")
            await asyncio.sleep(0.2)

    def subscribe(self, callback: Callable[[int, object], None], all_components: bool = False
                  ) -> Callable[[], None]:
        """Call callback(sysid, message) for every message from a vehicle's autopilot (all_components:
        also from its payload, camera or companion components); returns an unsubscribe."""
        listeners = self.state.component_listeners if all_components else self.state.listeners
        listeners.append(callback)
        return lambda: listeners.remove(callback) if callback in listeners else None

    async def telemetry(self, rate_hz: float = 5.0, sysids: Iterable[int] | None = None):
        """Fleet snapshots (a list of plain dicts) at rate_hz, for dashboards and the web layer."""
        wanted = None if sysids is None else set(sysids)
        while True:
            yield [v.snapshot() for v in self.vehicles() if wanted is None or v.sysid in wanted]
            await asyncio.sleep(1.0 / rate_hz)

    def link_health(self) -> list[dict]:
        now = self.now()
        out = []
        for v in self.vehicles():
            link = next((lk for lk in self.links if lk.name == v.link), None)
            stats = link.stats.get((v.sysid, 1)) if link else None
            out.append({"sysid": v.sysid, "link": v.link, "last_message_age_s": round(now - v.last_heard_s, 3),
                        "received": stats.received if stats else 0, "lost": stats.lost if stats else 0,
                        "loss_fraction": round(stats.loss_fraction, 4) if stats else 0.0})
        return out

    # -- commands ----------------------------------------------------------------------------------
    async def command(self, sysid: int, command: int, *params: float, timeout_s: float | None = None,
                      retries: int | None = None, frame: int | None = None):
        """COMMAND_LONG (or COMMAND_INT when frame is given: params 5/6 are lat/lon degrees).

        Returns the COMMAND_ACK; raises CommandError unless it is ACCEPTED.
        """
        p = list(params) + [0.0] * (7 - len(params))
        timeout = self.command_timeout_s if timeout_s is None else timeout_s
        attempts = 1 + (self.command_retries if retries is None else retries)
        for confirmation in range(attempts):
            fut = self.expect(sysid, "COMMAND_ACK", lambda a: a.command == command)
            if frame is None:
                msg = M.MAVLink_command_long_message(sysid, 1, command, min(confirmation, 255), *p)
            else:
                x = 0 if math.isnan(p[4]) else int(round(p[4] * 1e7))
                y = 0 if math.isnan(p[5]) else int(round(p[5] * 1e7))
                msg = M.MAVLink_command_int_message(sysid, 1, frame, command, 0, 0, p[0], p[1], p[2], p[3], x, y, p[6])
            self.send(sysid, msg)
            deadline = self.now() + timeout
            while True:
                try:
                    ack = await asyncio.wait_for(asyncio.shield(fut), max(deadline - self.now(), 0.0))
                except TimeoutError:
                    fut.cancel()
                    break
                if ack.result == M.MAV_RESULT_IN_PROGRESS:
                    fut = self.expect(sysid, "COMMAND_ACK", lambda a: a.command == command)
                    deadline = self.now() + 3.0
                    continue
                if ack.result != M.MAV_RESULT_ACCEPTED:
                    raise CommandError(sysid, command, ack.result)
                return ack
        raise CommandError(sysid, command, None, f"{attempts} attempts of {timeout} s")

    async def arm(self, sysid: int, force: bool = False):
        """Arm; a vehicle left in RTL or LAND on the ground (where PX4 refuses to arm) is put in HOLD first."""
        v = self.state.vehicle(sysid)
        if v is not None and v.mode in NO_ARM_MODES and not v.armed:
            await self.set_mode(sysid, "HOLD")
        deadline = self.now() + ARM_SETTLE_S
        while True:
            try:
                return await self.command(sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC if force else 0)
            except CommandError as exc:
                # TEMPORARILY_REJECTED is PX4's "not now": a check that settles, e.g. the estimator's
                # "GPS Vertical Pos Drift too high" for a few seconds after a landing.
                if exc.result != M.MAV_RESULT_TEMPORARILY_REJECTED or self.now() > deadline:
                    raise
            await asyncio.sleep(1.0)

    async def disarm(self, sysid: int, force: bool = False):
        return await self.command(sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC if force else 0)

    async def set_mode(self, sysid: int, mode: str):
        main, sub = mode_numbers(mode)
        return await self.command(sysid, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    async def takeoff(self, sysid: int, alt_m: float | None = None):
        """Take off to alt_m above home, or to the vehicle's MIS_TAKEOFF_ALT.

        The altitude travels in the command (param7, AMSL, from the vehicle's home), so the
        vehicle's saved MIS_TAKEOFF_ALT is left as its owner set it."""
        nan = math.nan
        amsl = nan
        if alt_m is not None:
            home = self.vehicle(sysid).home_alt_m
            if math.isnan(home):
                raise GcsError(f"vehicle {sysid}: home altitude unknown, cannot take off to {alt_m:g} m above it")
            amsl = home + float(alt_m)
        return await self.command(sysid, M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, amsl)

    async def arm_and_takeoff(self, sysid: int, alt_m: float | None = None):
        """Arm and take off back to back, since PX4 disarms an armed vehicle that does not take off
        within COM_DISARM_PRFLT (a group arm followed by a group takeoff can lose a vehicle that way
        when another vehicle's link is slow). From HOLD: PX4 refuses to arm in Mission mode without a
        valid mission, and would start the stored mission with one."""
        v = self.state.vehicle(sysid)
        if v is not None and not v.armed and v.mode != "HOLD":
            await self.set_mode(sysid, "HOLD")
        await self.arm(sysid)
        try:
            return await self.takeoff(sysid, alt_m)
        except CommandError as exc:
            # A takeoff that needed many resends on a lossy link can arrive after COM_DISARM_PRFLT
            # has disarmed the vehicle (10 s of vehicle time: 2.5 s of wall time at 4x): arm again,
            # once. A vehicle that refuses for another reason refuses again and the error stands.
            if exc.result not in (M.MAV_RESULT_DENIED, M.MAV_RESULT_TEMPORARILY_REJECTED):
                raise
            await self.arm(sysid)
            return await self.takeoff(sysid, alt_m)

    async def land(self, sysid: int):
        return await self.command(sysid, M.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    async def rtl(self, sysid: int):
        return await self.set_mode(sysid, "RTL")

    async def hold(self, sysid: int):
        return await self.set_mode(sysid, "HOLD")

    async def goto(self, sysid: int, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_mps: float = -1.0):
        return await self.command(sysid, M.MAV_CMD_DO_REPOSITION, speed_mps, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                                  math.nan, lat_deg, lon_deg, alt_amsl_m, frame=M.MAV_FRAME_GLOBAL_INT)

    async def set_message_rate(self, sysid: int, msgid: int, hz: float):
        """Ask for message `msgid` at `hz` (0: off); gcs.stream_watch then keeps it at that rate."""
        interval = -1 if hz <= 0 else int(1e6 / hz)
        ack = await self.command(sysid, M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, interval)
        kind = getattr(M.mavlink_map.get(msgid), "msgname", None)
        if kind is not None:
            self.streams.want(sysid, kind, hz)
        return ack

    # -- parameters --------------------------------------------------------------------------------
    async def get_param(self, sysid: int, name: str, timeout_s: float | None = None, retries: int | None = None,
                        component: int = AUTOPILOT) -> float | int:
        return await self.params.get(sysid, name, component, timeout_s, retries)

    async def set_param(self, sysid: int, name: str, value: float | int, param_type: int | None = None,
                        timeout_s: float | None = None, retries: int | None = None, component: int = AUTOPILOT,
                        remember: bool = False) -> float | int:
        """Set and confirm from the echo (resent until it comes, as QGC and MAVSDK do); refused for a
        parameter the component does not list. remember: journal the old value so `restore_params`
        can put it back after the mission."""
        return await self.params.set(sysid, name, value, component, param_type, remember, timeout_s, retries)

    async def restore_params(self, sysid: int, component: int = AUTOPILOT) -> dict[str, str]:
        return await self.params.restore(sysid, component)

    # -- missions ----------------------------------------------------------------------------------
    async def upload_mission(self, sysid: int, items: list[MissionItem],
                             mission_type: int = M.MAV_MISSION_TYPE_MISSION,
                             max_distance_m: float | None = None) -> None:
        """Upload a mission (or fence/rally list). Before anything is sent, every item that flies
        somewhere is checked: never at 0,0, never without a position, and (max_distance_m) never
        farther from the vehicle's home than the mission reaches (UploadRefused)."""
        v = self.vehicle(sysid)
        check_items(sysid, items, v.home_lat_deg, v.home_lon_deg, max_distance_m)
        request_types = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")

        def for_us(m) -> bool:
            return getattr(m, "mission_type", 0) == mission_type and m.target_system in (0, 255)

        count = M.MAVLink_mission_count_message(sysid, 1, len(items), mission_type)
        loop = asyncio.get_running_loop()
        sent_at: dict[int, float] = {}
        count_sent_at = -math.inf
        pending: list[asyncio.TimerHandle] = []
        last_seq = -1
        retries = 0

        def send_item(seq: int) -> None:
            if seq == 0 and (wait := count_sent_at + ITEM_GUARD_S - loop.time()) > 0:
                # A count still in flight must reach PX4 before item 0: after it, PX4 answers a count
                # with an error ("Busy") that ends the upload.
                pending.append(loop.call_later(wait, send_item, 0))
                return
            if loop.time() - sent_at.get(seq, -math.inf) >= ITEM_GUARD_S:
                sent_at[seq] = loop.time()
                self.send(sysid, items[seq].wire(seq, sysid, mission_type))

        def send_count() -> None:
            nonlocal count_sent_at
            count_sent_at = loop.time()
            self.send(sysid, count)

        fut = self.expect(sysid, request_types, for_us)
        send_count()
        try:
            while True:
                try:
                    msg = await asyncio.wait_for(fut, self.mission_timeout_s)
                except TimeoutError:
                    retries += 1
                    if retries > self.mission_retries:
                        raise MissionTransferError(sysid, "upload", None) from None
                    fut = self.expect(sysid, request_types, for_us)
                    if last_seq < 0:
                        send_count()
                    elif last_seq == len(items) - 1:
                        send_item(last_seq)  # its ACK may be lost: PX4 acknowledges the last item again
                    continue
                fut = self.expect(sysid, request_types, for_us)
                if msg.get_type() == "MISSION_ACK":
                    if msg.type != M.MAV_MISSION_ACCEPTED:
                        detail = ""
                        if 0 <= last_seq < len(items):
                            entry = M.enums["MAV_CMD"].get(items[last_seq].command)
                            detail = f"at item {last_seq} ({entry.name if entry else items[last_seq].command})"
                        raise MissionTransferError(sysid, "upload", msg.type, detail)
                    return
                if not 0 <= msg.seq < len(items):
                    raise MissionTransferError(sysid, "upload", M.MAV_MISSION_INVALID_SEQUENCE,
                                               f"asked for {msg.seq}")
                if msg.seq < last_seq:
                    # A late copy of a request already answered (PX4 re-requests on its own timer, and
                    # a jittery link reorders): PX4 asks for items in order only, and ignores an item
                    # it did not ask for, so answering it, or resending it later, would stall the
                    # transfer until PX4's next re-request. Keep waiting for the item asked for now.
                    continue
                retries = 0
                last_seq = msg.seq
                send_item(msg.seq)
        finally:
            fut.cancel()
            for timer in pending:
                timer.cancel()

    async def upload_fence(self, sysid: int, vertices_lat_lon: list[tuple[float, float]],
                           max_distance_m: float | None = None) -> None:
        """One inclusion polygon as the vehicle's geofence (MAV_MISSION_TYPE_FENCE); the autopilot
        then acts on a breach itself (PX4: GF_ACTION), link or no link."""
        n = len(vertices_lat_lon)
        if n < 3:
            raise GcsError(f"vehicle {sysid}: a fence polygon needs at least 3 vertices, got {n}")
        items = [MissionItem(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, float(lat), float(lon), 0.0,
                             param1=float(n), param4=0.0, frame=M.MAV_FRAME_GLOBAL)
                 for lat, lon in vertices_lat_lon]
        await self.upload_mission(sysid, items, M.MAV_MISSION_TYPE_FENCE, max_distance_m=max_distance_m)

    async def download_mission(self, sysid: int, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> list[MissionItem]:
        count = await self._mission_exchange(
            sysid, M.MAVLink_mission_request_list_message(sysid, 1, mission_type), "MISSION_COUNT",
            lambda m: getattr(m, "mission_type", 0) == mission_type)
        items = []
        for seq in range(count.count):
            msg = await self._mission_exchange(
                sysid, M.MAVLink_mission_request_int_message(sysid, 1, seq, mission_type), "MISSION_ITEM_INT",
                lambda m, s=seq: m.seq == s)
            items.append(MissionItem.from_wire(msg))
        self.send(sysid, M.MAVLink_mission_ack_message(sysid, 1, M.MAV_MISSION_ACCEPTED, mission_type))
        return items

    async def clear_mission(self, sysid: int, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> None:
        ack = await self._mission_exchange(sysid, M.MAVLink_mission_clear_all_message(sysid, 1, mission_type),
                                           "MISSION_ACK", None)
        if ack.type != M.MAV_MISSION_ACCEPTED:
            raise MissionTransferError(sysid, "clear", ack.type)

    async def _mission_exchange(self, sysid: int, request, reply: str, cond):
        for _ in range(self.mission_retries + 1):
            fut = self.expect(sysid, reply, cond)
            self.send(sysid, request)
            try:
                return await asyncio.wait_for(fut, self.mission_timeout_s)
            except TimeoutError:
                continue
        raise MissionTransferError(sysid, reply.lower(), None)

    # -- groups ------------------------------------------------------------------------------------
    async def group(self, sysids: Iterable[int], action: str, stagger_s: float = 0.0, **kwargs) -> dict[int, Outcome]:
        """Run one action on many vehicles at once; every vehicle gets its own outcome."""
        fn = {"arm": self.arm, "disarm": self.disarm, "takeoff": self.takeoff, "arm_takeoff": self.arm_and_takeoff,
              "land": self.land, "rtl": self.rtl,
              "hold": self.hold, "goto": self.goto, "set_mode": self.set_mode}.get(action)
        if fn is None:
            raise GcsError(f"unknown group action {action!r}")
        ids = list(dict.fromkeys(sysids))

        async def one(k: int, sysid: int) -> Outcome:
            if stagger_s > 0:
                await asyncio.sleep(k * stagger_s)
            try:
                await fn(sysid, **kwargs)
                return Outcome(sysid, True)
            except CommandError as exc:
                return Outcome(sysid, False, str(exc), exc.result)
            except GcsError as exc:
                return Outcome(sysid, False, str(exc))

        results = await asyncio.gather(*(one(k, s) for k, s in enumerate(ids)))
        return {r.sysid: r for r in results}

    async def cluster_rtl(self, sysids: Iterable[int], layer_m: float = 5.0, min_alt_m: float = 0.0
                          ) -> dict[int, Outcome]:
        """RTL for a cluster: each vehicle returns on its own altitude layer.

        PX4's RTL climbs to RTL_RETURN_ALT and flies straight home; a cluster doing that at one
        altitude crosses paths. Layers layer_m apart (from the highest current altitude up)
        keep the return legs vertically separated.
        """
        ids = list(dict.fromkeys(sysids))
        base = max((self.vehicle(s).relative_alt_m for s in ids if s in self.state.vehicles), default=10.0)
        base = max(10.0 if math.isnan(base) else base, min_alt_m)  # min_alt_m: e.g. above the tallest obstacle
        outcomes: dict[int, Outcome] = {}
        for k, s in enumerate(ids):
            try:
                layer = rtl_layer_m(k, base, layer_m)
                await self.set_param(s, "RTL_RETURN_ALT", layer, remember=True)
                await self.set_param(s, "RTL_DESCEND_ALT", layer, remember=True)
            except GcsError as exc:
                outcomes[s] = Outcome(s, False, str(exc))
        rtl = await self.group([s for s in ids if s not in outcomes], "rtl")
        return {**outcomes, **rtl}

    # -- offboard ----------------------------------------------------------------------------------
    def send_position_target(self, sysid: int, pos_ned_m, vel_ned_mps=None, acc_ned_mps2=None,
                             yaw_rad: float = math.nan, time_boot_ms: int = 0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in the vehicle's own local frame; None parts are masked."""
        mask = 0
        pos = [0.0, 0.0, 0.0] if pos_ned_m is None else [float(x) for x in pos_ned_m]
        vel = [0.0, 0.0, 0.0] if vel_ned_mps is None else [float(x) for x in vel_ned_mps]
        acc = [0.0, 0.0, 0.0] if acc_ned_mps2 is None else [float(x) for x in acc_ned_mps2]
        if pos_ned_m is None:
            mask |= 0b111
        if vel_ned_mps is None:
            mask |= 0b111000
        if acc_ned_mps2 is None:
            mask |= 0b111000000
        if math.isnan(yaw_rad):
            mask |= 1024
        mask |= 2048  # no yaw rate
        link = self._link_for(sysid)
        # Packed straight into its wire order (gcs.wire): the loop sends one per vehicle per tick.
        payload = _SETPOINT.pack(time_boot_ms, *pos, *vel, *acc, 0.0 if math.isnan(yaw_rad) else yaw_rad, 0.0,
                                 mask, link.wire_sysid(sysid), 1, M.MAV_FRAME_LOCAL_NED)
        link.send_payload(sysid, M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, _SETPOINT_CRC_EXTRA, payload)
