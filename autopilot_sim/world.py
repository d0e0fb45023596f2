"""The simulated world: obstacles, intruders, a PM2.5 field and water sampling sites.

World file (JSON). Every length is metres in the world's local NED frame, whose origin is the
fleet's `home` (lat, lon, alt AMSL); `north_m`/`east_m` are offsets from it. All keys optional:

{
  "home": {"lat_deg": 30.27, "lon_deg": 120.15, "alt_m": 10.0},   # or "origin": the same
  "vehicle_radius_m": 0.3,
  "spawn": [{"north_m": 0, "east_m": 0, "yaw_deg": 0}, ...],     # else a grid, 4 m apart
  "obstacles": [{"north_m": 40, "east_m": 5, "radius_m": 3, "height_m": 60}],
  "intruders": [{"id": 1, "callsign": "INTR1", "radius_m": 1.0, "speed_mps": 8, "loop": true,
                 "waypoints": [[n, e, alt_up_m], ...]}],
  "pm25": {"before": {"base_ugm3": 45, "sources": [{"north_m": 0, "east_m": 0, "sigma_m": 60,
                                                   "peak_ugm3": 5, "alt_scale_m": 50}]},
           "after":  {...}, "noise_ugm3": 0.3},
  "water_sites": [{"id": 1, "north_m": 10, "east_m": 20, "radius_m": 5,
                   "periods": {"flood": {"pH": 7.1, "COD": 12, "TP": 0.08, "NH3N": 0.3, "DO": 6.5},
                               "normal": {...}, "dry": {...}}}],
  "water_noise_fraction": 0.01
}

`home` (alias `origin`) anchors the frame to the Earth. The emulator falls back to a default
home; the standalone payload (`uavcluster payload`), flying beside a real PX4, anchors a world
without one at the vehicle's HOME_POSITION instead (`World.origin` is None then).

Obstacles are vertical cylinders from the ground up to height_m. Intruders move along their
waypoints at speed_mps (looping or bouncing) and are reported to the GCS as ADSB_VEHICLE.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SimError

WATER_INDICATORS = ("pH", "COD", "TP", "NH3N", "DO")
WATER_PERIODS = ("flood", "normal", "dry")
# Every vehicle reports every intruder as ADSB_VEHICLE on both links at 2 Hz: the simulated traffic is
# bounded here, as a real receiver reports a bounded number of tracks.
MAX_INTRUDERS = 100
PM25_PHASES = ("before", "after")


@dataclass(frozen=True)
class Home:
    lat_deg: float = 30.2741
    lon_deg: float = 120.1551
    alt_m: float = 10.0


@dataclass
class Intruder:
    id: int
    callsign: str
    radius_m: float
    speed_mps: float
    waypoints_ned: np.ndarray  # (K,3) NED (down positive)
    loop: bool = True

    def __post_init__(self) -> None:
        seg = np.diff(self.waypoints_ned, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._path_len = float(self._seg_len.sum())

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (NED) at time t_s."""
        pts = self.waypoints_ned
        if len(pts) == 1 or self._path_len <= 0 or self.speed_mps <= 0:
            return pts[0].copy(), np.zeros(3)
        s = self.speed_mps * t_s
        direction = 1.0
        if self.loop:
            # Closed loop: go back to the first point too.
            closing = float(np.linalg.norm(pts[0] - pts[-1]))
            total = self._path_len + closing
            s = s % total
            if s > self._path_len:
                frac = (s - self._path_len) / max(closing, 1e-9)
                vel = (pts[0] - pts[-1]) / max(closing, 1e-9) * self.speed_mps
                return pts[-1] + frac * (pts[0] - pts[-1]), vel
        else:
            s = s % (2 * self._path_len)
            if s > self._path_len:
                s = 2 * self._path_len - s
                direction = -1.0
        cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        i = int(min(np.searchsorted(cum, s, side="right") - 1, len(self._seg_len) - 1))
        frac = (s - cum[i]) / max(self._seg_len[i], 1e-9)
        unit = (pts[i + 1] - pts[i]) / max(self._seg_len[i], 1e-9)
        return pts[i] + frac * (pts[i + 1] - pts[i]), direction * unit * self.speed_mps


@dataclass
class Pm25Field:
    """Base level plus Gaussian plumes decaying with height."""

    base_ugm3: float
    sources: list[dict] = field(default_factory=list)

    def value(self, north_m: np.ndarray, east_m: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
        v = np.full(np.shape(north_m), float(self.base_ugm3))
        for src in self.sources:
            d2 = (north_m - src["north_m"]) ** 2 + (east_m - src["east_m"]) ** 2
            sigma = float(src.get("sigma_m", 50.0))
            alt_scale = float(src.get("alt_scale_m", 1e9))
            v = v + float(src["peak_ugm3"]) * np.exp(-d2 / (2 * sigma * sigma)) * np.exp(
                -np.maximum(alt_m, 0.0) / alt_scale
            )
        return v


@dataclass
class WaterSite:
    id: int
    north_m: float
    east_m: float
    radius_m: float
    periods: dict[str, dict[str, float]]


@dataclass
class World:
    home: Home = field(default_factory=Home)
    vehicle_radius_m: float = 0.3
    spawn: list[dict] = field(default_factory=list)
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # north, east, radius, height
    intruders: list[Intruder] = field(default_factory=list)
    pm25: dict[str, Pm25Field] = field(default_factory=dict)
    pm25_noise_ugm3: float = 0.3
    water_sites: list[WaterSite] = field(default_factory=list)
    water_noise_fraction: float = 0.01
    origin: Home | None = None  # the home/origin the file gave, if it gave one

    # -- loading -----------------------------------------------------------------------------
    @classmethod
    def from_file(cls, path: str | Path) -> World:
        """Load a world file; a bare name such as `demo` means a world shipped with the emulator."""
        builtin = Path(__file__).parent / "worlds" / f"{path}.json"
        if not Path(path).exists() and builtin.exists():
            path = builtin
        try:
            data = json.loads(Path(path).read_text())
        except OSError as exc:
            raise SimError(f"cannot read world file {path}: {exc}") from exc
        except json.JSONDecodeError as exc:
            raise SimError(f"world file {path} is not valid JSON: {exc}") from exc
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict) -> World:
        if not isinstance(data, dict):
            raise SimError("world must be a JSON object")
        try:
            given = data.get("home", data.get("origin"))
            origin = Home(**{k: float(v) for k, v in given.items()}) if given is not None else None
            home = origin or Home()
            obstacles = np.array(
                [[float(o["north_m"]), float(o["east_m"]), float(o["radius_m"]), float(o.get("height_m", 1e4))]
                 for o in data.get("obstacles", [])],
                dtype=float,
            ).reshape(-1, 4)
            if len(data.get("intruders", [])) > MAX_INTRUDERS:
                raise SimError(f"at most {MAX_INTRUDERS} intruders in a world (ADS-B traffic grows with each)")
            intruders = [
                Intruder(
                    id=int(i.get("id", k + 1)),
                    callsign=str(i.get("callsign", f"INTR{k + 1}"))[:8],
                    radius_m=float(i.get("radius_m", 1.0)),
                    speed_mps=float(i.get("speed_mps", 5.0)),
                    waypoints_ned=np.array([[float(p[0]), float(p[1]), -float(p[2])] for p in i["waypoints"]]),
                    loop=bool(i.get("loop", True)),
                )
                for k, i in enumerate(data.get("intruders", []))
            ]
            pm = data.get("pm25", {})
            pm25 = {
                phase: Pm25Field(float(pm[phase].get("base_ugm3", 0.0)), list(pm[phase].get("sources", [])))
                for phase in PM25_PHASES
                if phase in pm
            }
            sites = []
            for k, s in enumerate(data.get("water_sites", [])):
                periods = {p: {ind: float(s["periods"][p][ind]) for ind in WATER_INDICATORS}
                           for p in s.get("periods", {})}
                unknown = set(periods) - set(WATER_PERIODS)
                if unknown:
                    raise SimError(f"water site {k}: unknown periods {sorted(unknown)}")
                sites.append(WaterSite(int(s.get("id", k + 1)), float(s["north_m"]), float(s["east_m"]),
                                       float(s.get("radius_m", 5.0)), periods))
            world = cls(
                home=home,
                vehicle_radius_m=float(data.get("vehicle_radius_m", 0.3)),
                spawn=list(data.get("spawn", [])),
                obstacles=obstacles,
                intruders=intruders,
                pm25=pm25,
                pm25_noise_ugm3=float(pm.get("noise_ugm3", 0.3)),
                water_sites=sites,
                water_noise_fraction=float(data.get("water_noise_fraction", 0.01)),
                origin=origin,
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SimError(f"invalid world: {exc!r}") from exc
        if np.any(obstacles[:, 2:] <= 0):
            raise SimError("obstacle radius_m and height_m must be positive")
        return world

    # -- queries -----------------------------------------------------------------------------
    def spawn_positions(self, n: int, spacing_m: float = 4.0, first_slot: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """World NED positions (on the ground) and yaws of n vehicles at spawn slots first_slot.. (a
        second emulator flying the same world continues the first one's slots instead of landing on them)."""
        pos = np.zeros((n, 3))
        yaw = np.zeros(n)
        per_row = 10
        for i in range(n):
            k = first_slot + i
            if k < len(self.spawn):
                pos[i] = [float(self.spawn[k]["north_m"]), float(self.spawn[k]["east_m"]), 0.0]
                yaw[i] = math.radians(float(self.spawn[k].get("yaw_deg", 0.0)))
            else:
                pos[i] = [-(k // per_row) * spacing_m, (k % per_row) * spacing_m, 0.0]
        return pos, yaw

    def intruder_states(self, t_s: float) -> list[tuple[Intruder, np.ndarray, np.ndarray]]:
        return [(i, *i.state_at(t_s)) for i in self.intruders]

    def pm25_at(self, pos_ned: np.ndarray, phase: str) -> np.ndarray:
        fld = self.pm25.get(phase)
        if fld is None:
            return np.full(pos_ned.shape[0], np.nan)
        return fld.value(pos_ned[:, 0], pos_ned[:, 1], -pos_ned[:, 2])

    def water_site_near(self, north_m: float, east_m: float) -> WaterSite | None:
        best, best_d = None, math.inf
        for s in self.water_sites:
            d = math.hypot(north_m - s.north_m, east_m - s.east_m)
            if d <= s.radius_m and d < best_d:
                best, best_d = s, d
        return best

    def water_site_within(self, north_m: float, east_m: float, radius_m: float) -> WaterSite | None:
        """The nearest site at most radius_m away horizontally (the payload's PLD_SITE_RAD)."""
        best, best_d = None, math.inf
        for s in self.water_sites:
            d = math.hypot(north_m - s.north_m, east_m - s.east_m)
            if d <= radius_m and d < best_d:
                best, best_d = s, d
        return best
