"""The service behind the HTTP layer: the GCS connection and the fleet's state, officers' tokens
and the alerts, with the parts that do the work composed here.

- `missions` (mission_runner.MissionRunner): the missions' lifecycle;
- `reads` (mission_reads.MissionReads): what is answered about missions and their results;
- `fleet` (fleet_commands.FleetCommands): group commands and ad-hoc formations;
- `audit` (audit.AuditLog): every command an officer gave.

One asyncio loop runs the GroundControl, every mission task and the HTTP handlers.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

from sqlalchemy import select

from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl
from gcs.obstacle_map import load_geojson
from gcs.parameters import AUTOPILOT
from mission import geo
from mission.planner import FleetView, MissionLimits
from mission.preflight import PAYLOAD

from .audit import AuditLog
from .auth import Principal, authenticate, hash_token, revoke_officer
from .db import ParamOriginal, make_engine, session_factory, utcnow
from .errors import NotFound, Unavailable
from .fleet_commands import FleetCommands
from .metrics import Metrics
from .mission_reads import MissionReads
from .mission_runner import MissionRunner
from .records import DbJournal, json_safe

log = logging.getLogger("api")
# A revoked token keeps working at most this long when another process (`uavcluster officer revoke`)
# revoked it; a revocation through this service clears the cache at once.
TOKEN_CACHE_S = 0.5
PARAM_LIST_POLL_S = 2.0  # how often newly heard vehicles are looked for, to fetch their parameter lists
PARAM_LISTS_AT_ONCE = 8  # a large fleet's lists are fetched a few at a time, not all in one burst
CONNECTED_S = 3.0  # a vehicle heard within this is connected


@dataclass
class ServiceSettings:
    db_url: str = "sqlite:///uavcluster.db"
    gcs_urls: list[str] = field(default_factory=lambda: ["udpin://0.0.0.0:14550"])
    time_scale: float = 1.0  # vehicle seconds per wall second (the emulator's --speedup)
    origin: tuple[float, float, float] | None = None  # fleet frame; default: home of the lowest sysid
    limits: MissionLimits = field(default_factory=MissionLimits)
    obstacle_map: dict | None = None  # GeoJSON FeatureCollection (gcs.obstacle_map), checked and avoided
    geofence: dict | None = None  # GeoJSON Polygon (lon/lat): every mission stays inside it
    signing_key: bytes | None = None  # MAVLink 2 key (gcs.signing): sent frames signed, only signed ones believed
    allowed_vehicles: frozenset[int] | None = None  # system ids that may become vehicles (None: 1-254)
    networks: list = field(default_factory=list)  # gcs.networks.NetworkSpec each; empty: gcs_urls, one network
    cors_origins: tuple[str, ...] = ()  # browser origins allowed to call the API (none: CORS off)
    metrics_token: str | None = None  # a scrape token that opens /metrics too (Prometheus' bearer_token)
    tiles_url: str | None = None  # an XYZ tile URL the web console draws under its own base map (api/console)
    forwards: list = field(default_factory=list)  # gcs.forwarding.ForwardSpec each: QGroundControl/MAVProxy endpoints
    forward_readonly: bool = False  # forwarded GCSs may read but not command (their commands dropped)


class Service:
    def __init__(self, settings: ServiceSettings, gcs: GroundControl | None = None):
        self.settings = settings
        self.engine = make_engine(settings.db_url)
        self.sessions = session_factory(self.engine)
        self.gcs = gcs or GroundControl(allowed_vehicles=settings.allowed_vehicles)
        self.metrics = Metrics()
        self.metrics.track_mavlink(self.gcs)
        # A new system id, a forged sender or a moved vehicle is the officer's business too.
        self.gcs.trust.alert_listeners.append(lambda sysid, kind, message: self.alert(None, sysid, kind, message))
        self._frame: FleetFrame | None = None
        self._limits: MissionLimits | None = None
        self._principals: dict[str, tuple[float, Principal]] = {}  # token hash -> (expiry, principal)
        self._param_lists: asyncio.Task | None = None
        self.alerts: deque[dict] = deque(maxlen=1000)  # watchdog alarms, newest last; `seq` orders them
        self._alert_seq = 0
        self.audit = AuditLog(self.sessions)
        self.reads = MissionReads(self.sessions, self._off_loop)
        self.missions = MissionRunner(self, self.audit, self.reads)
        self.fleet = FleetCommands(self)
        self.metrics.track_service(self)  # after missions and fleet: the collector reads both
        self.forwarders: list = []  # gcs.forwarding.Forwarder each, opened with the links
        self.metrics.track_forwarding(self.forwarders)

    @property
    def running(self):
        """The missions in flight (mission id -> RunningMission)."""
        return self.missions.running

    async def _off_loop(self, fn, *args):
        return await self.missions.off_loop(fn, *args)

    # -- lifecycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        self.missions.recover()
        self.gcs.params.store = DbJournal(self.sessions)
        with self.sessions() as s:
            self.gcs.params.load_journal((r.sysid, r.component, r.name, r.value, r.param_type)
                                         for r in s.scalars(select(ParamOriginal)).all())
        for spec in self.settings.networks:  # several MAVLink networks: vehicle id = sysid_offset + sysid
            await self.gcs.add_network(spec, signing_key=self.settings.signing_key)
        for k, url in enumerate([] if self.settings.networks else self.settings.gcs_urls):
            await self.gcs.connect(url, name=f"link{k}", signing_key=self.settings.signing_key)
        await self._open_forwards()
        self._param_lists = asyncio.create_task(self._fetch_param_lists())
        await self.missions.start()

    async def stop(self) -> None:
        await self.missions.stop()
        if self._param_lists:
            self._param_lists.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._param_lists
        for forwarder in self.forwarders:
            forwarder.close()
        await self.gcs.close()
        self.engine.dispose()

    async def _open_forwards(self) -> None:
        """The --forward endpoints, each bridged to its network's links (gcs.forwarding)."""
        from gcs.forwarding import Forwarder, network_links

        names = [spec.name for spec in self.settings.networks]
        for spec in self.settings.forwards:
            forwarder = Forwarder(spec, network_links(self.gcs.links, spec.network, names),
                                  readonly=spec.readonly or self.settings.forward_readonly,
                                  on_command=self._audit_forwarded)
            await forwarder.open()
            self.forwarders.append(forwarder)

    def _audit_forwarded(self, source: str, vehicle: int, msg, dropped: bool, repeats: int) -> None:
        """A command a forwarded GCS sent (QGroundControl on a --forward port) in the audit log: who is
        its source (forward URL and address), vehicle 0 the whole network."""
        detail = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        if repeats > 1:
            detail["repeats"] = repeats  # a setpoint stream: one entry per second
        outcome = "dropped: read-only forward" if dropped else "forwarded"
        self.audit.record(source[:80], f"mavlink.{msg.get_type()}"[:40], f"vehicle/{vehicle}", detail, outcome)

    # -- fleet state -------------------------------------------------------------------------------
    def busy(self) -> dict[int, int]:
        """sysid -> the mission it flies (0: an ad-hoc formation or goto)."""
        out = self.missions.busy_vehicles()
        out.update({s: 0 for s in self.fleet.formations})
        return out

    def fleet_view(self) -> FleetView:
        return FleetView({v.sysid: v for v in self.gcs.vehicles()}, self.busy(), self.gcs.now())

    def frame(self) -> FleetFrame:
        if self._frame is None:
            if self.settings.origin is not None:
                self._frame = FleetFrame(*self.settings.origin)
            else:
                homed = [v for v in self.gcs.vehicles() if not math.isnan(v.home_lat_deg)]
                if not homed:
                    raise Unavailable("no vehicle has reported a home position yet: the fleet frame is unknown")
                self._frame = FleetFrame.at_home_of(min(homed, key=lambda v: v.sysid))
        return self._frame

    def limits(self) -> MissionLimits:
        """The configured limits with the obstacle map in the fleet frame (known once the frame is)."""
        if self._limits is None:
            obstacles = None
            if self.settings.obstacle_map:
                obstacles = load_geojson(self.settings.obstacle_map, self.frame())
            fence = geo.area_to_local(self.settings.geofence, self.frame()) if self.settings.geofence else None
            self._limits = dataclasses.replace(self.settings.limits, obstacles=obstacles, fence_ne=fence)
        return self._limits

    def safe_return_alt_m(self) -> float:
        """Above the tallest mapped obstacle (its height_m) by 5 m: an unplanned RTL flies straight home."""
        heights = [float(f.get("properties", {}).get("height_m") or 0.0)
                   for f in (self.settings.obstacle_map or {}).get("features", [])]
        return max(heights, default=-5.0) + 5.0

    def vehicle_snapshot(self, sysid: int) -> dict:
        v = self.gcs.state.vehicle(sysid)
        if v is None:
            known = ", ".join(str(s) for s in sorted(x.sysid for x in self.gcs.vehicles())) or "none"
            raise NotFound(f"unknown vehicle {sysid} (known: {known})")
        snap = json_safe(v.snapshot())
        snap["last_heard_age_s"] = round(self.gcs.now() - v.last_heard_s, 3)
        snap["mission_id"] = self.busy().get(sysid)
        snap["messages"] = [{"time_s": round(t, 3), "severity": int(sev), "text": str(text)}
                            for t, sev, text in list(v.statustext)[-5:]]
        return snap

    def vehicles(self) -> list[dict]:
        return [self.vehicle_snapshot(v.sysid) for v in sorted(self.gcs.vehicles(), key=lambda v: v.sysid)]

    def connected(self, vehicle) -> bool:
        return self.gcs.now() - vehicle.last_heard_s < CONNECTED_S

    def health(self) -> dict:
        vehicles = self.gcs.vehicles()
        connected = [v for v in vehicles if self.connected(v)]
        return {"status": "ok", "vehicles": len(vehicles), "vehicles_connected": len(connected),
                "vehicles_ready": sum(1 for v in connected if v.healthy and not math.isnan(v.home_lat_deg)),
                "missions_active": len(self.missions.running)}

    # -- officers ----------------------------------------------------------------------------------
    def authenticate(self, authorization: str | None) -> Principal:
        """Bearer token -> officer, cached for TOKEN_CACHE_S (a database lookup per request costs more than
        the request); a revoked token stops working within that time."""
        key = hash_token(authorization or "")
        hit = self._principals.get(key)
        now = time.monotonic()
        if hit is not None and hit[0] > now:
            return hit[1]
        with self.sessions() as s:
            who = authenticate(s, authorization)
        if len(self._principals) > 10_000:
            self._principals.clear()
        self._principals[key] = (now + TOKEN_CACHE_S, who)
        return who

    def revoke(self, name: str, who: Principal) -> None:
        """Revoke an officer's token now: its cached sessions go too, and its open WebSockets close at
        their next check. NotFound if there is no such officer."""
        with self.sessions() as s:
            found = revoke_officer(s, name)
        if not found:
            raise NotFound(f"no officer {name!r}")
        self._principals = {k: v for k, v in self._principals.items() if v[1].name != name}
        self.audit.record(who, "officer.revoke", name, {}, "revoked")

    # -- alerts ------------------------------------------------------------------------------------
    def alert(self, mission_id: int | None, sysid: int, kind: str, message: str) -> None:
        """An alarm the officer must see: logged, kept for the WebSocket."""
        self._alert_seq += 1
        entry = {"seq": self._alert_seq, "time": utcnow().isoformat(), "mission_id": mission_id,
                 "vehicle": sysid, "kind": kind, "message": message}
        self.alerts.append(entry)
        log.warning("alert (mission %s): %s", mission_id, message)

    def alerts_since(self, seq: int) -> list[dict]:
        return [a for a in self.alerts if a["seq"] > seq]

    async def _fetch_param_lists(self) -> None:
        """Every vehicle's parameter lists (autopilot, payload) fetched once it is heard, as QGC does on
        connect: a mission's first parameter write then waits for one exchange, not a whole list
        streamed over a lossy link. A list that did not come whole is tried again."""
        fetching: dict[tuple[int, int], asyncio.Task] = {}
        while True:
            now = self.gcs.now()
            fetching = {key: task for key, task in fetching.items() if not task.done()}
            for v in self.gcs.vehicles():
                for component in (AUTOPILOT, PAYLOAD):
                    key = (v.sysid, component)
                    if (len(fetching) >= PARAM_LISTS_AT_ONCE or key in fetching or self.gcs.params.listed(*key)
                            or (component == PAYLOAD and not v.has_component(PAYLOAD, now))):
                        continue
                    fetching[key] = asyncio.create_task(self.gcs.params.fetch_list(*key))
            await asyncio.sleep(PARAM_LIST_POLL_S)
