"""The request and response bodies of the API, split by direction: a *Create model is what a
client sends, a *Public model what the service answers."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from mission.spec import KINDS, MAX_MISSION_VEHICLES, MissionSpec, VehicleId

from .status import MissionStatus


def _goto_schema(schema: dict) -> None:
    # what _goto_needs_a_point checks, published: a goto names its point
    schema["if"] = {"properties": {"action": {"const": "goto"}}, "required": ["action"]}
    schema["then"] = {"required": ["latitude_deg", "longitude_deg"],
                      "properties": {"latitude_deg": {"type": "number"}, "longitude_deg": {"type": "number"}}}


class FleetCommand(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_goto_schema)

    action: Literal["arm", "disarm", "takeoff", "land", "rtl", "hold", "formation", "goto"]
    vehicles: list[VehicleId] = Field(..., min_length=1, max_length=MAX_MISSION_VEHICLES)
    altitude_m: float | None = Field(None, ge=2.0, le=120.0, description="takeoff / formation altitude")
    shape: Literal["line", "wedge", "column", "circle", "grid"] = "wedge"
    spacing_m: float = Field(8.0, ge=3.0, le=50.0)
    heading_deg: float = Field(0.0, ge=-360.0, le=360.0)
    speed_mps: float = Field(3.0, ge=0.0, le=12.0)
    duration_s: float = Field(30.0, gt=0.0, le=3600.0)
    avoidance: Literal["filter", "mpc"] = Field("filter", description="formation: safety filter or DCBF-MPC")
    latitude_deg: float | None = Field(None, ge=-90.0, le=90.0, description="goto: where the group's centre goes")
    longitude_deg: float | None = Field(None, ge=-180.0, le=180.0)

    @model_validator(mode="after")
    def _goto_needs_a_point(self):
        if self.action == "goto" and (self.latitude_deg is None or self.longitude_deg is None):
            raise ValueError("goto: give latitude_deg and longitude_deg")
        return self

    def parameters(self) -> dict:
        """The keyword arguments of this action (FleetCommands.command)."""
        if self.action == "goto":
            return {"latitude_deg": self.latitude_deg, "longitude_deg": self.longitude_deg,
                    "altitude_m": self.altitude_m, "speed_mps": self.speed_mps}
        if self.action == "formation":
            return self.model_dump(exclude={"action", "vehicles", "latitude_deg", "longitude_deg"})
        return {"altitude_m": self.altitude_m} if self.action == "takeoff" else {}


# -- what a client sends ---------------------------------------------------------------------------
MissionCreate = Annotated[MissionSpec, Field(discriminator="type")]
FleetCommandCreate = FleetCommand


# -- what the service answers ----------------------------------------------------------------------
Number = float | None  # JSON has no NaN: an unknown value (no fix yet, no battery report) is null


class Public(BaseModel):
    """An answer: every field the service promises, and any it adds later (extra allowed, so an older
    client keeps working)."""

    model_config = ConfigDict(extra="allow")


class MissionPublic(Public):
    id: int
    type: Literal[KINDS]
    owner: str
    status: MissionStatus
    progress: float = Field(..., ge=0.0, le=1.0, description="fraction of the mission's work done")
    message: str | None = Field(None, description="why it failed, was aborted, or what was partial")
    vehicles: list[int] = Field(..., description="system ids of the vehicles it flies")
    spec: dict[str, Any] = Field(..., description="the request as validated (listings leave out its geometry)")
    vehicle_progress: dict[str, int] | None = Field(None, description="sysid -> last waypoint reached")
    created_at: str | None = Field(None, description="ISO 8601")
    started_at: str | None = None
    finished_at: str | None = None
    first_setpoint_ms: float | None = Field(None, description="request to every vehicle's first flight command")
    samples: int | None = Field(None, description="payload samples and track points stored")


class MissionResultPublic(Public):
    """The evaluation of a finished mission; its fields beside `mission` depend on the mission type
    (a dust map, a water evaluation, a patrol's coverage)."""

    mission: MissionPublic


class StatusText(BaseModel):
    time_s: float
    severity: int
    text: str


class HomePublic(BaseModel):
    lat_deg: Number
    lon_deg: Number
    alt_m: Number


class VehicleMissionPublic(BaseModel):
    seq: int = Field(..., description="current mission item (-1: none)")
    total: int
    state: int


class VehiclePublic(Public):
    sysid: int = Field(..., description="vehicle id: its network's sysid_offset + network_sysid")
    link: str = Field(..., description="the MAVLink network (link) it is heard on")
    network_sysid: int = Field(..., description="its own MAVLink system id on that network")
    armed: bool
    mode: str
    in_air: bool
    landed_state: int
    position_ned_m: list[Number]
    velocity_ned_mps: list[Number]
    lat_deg: Number
    lon_deg: Number
    alt_m: Number
    relative_alt_m: Number
    attitude_rad: list[Number]
    battery_v: Number
    battery_remaining: Number = Field(..., description="fraction 0..1")
    health: dict[str, bool]
    healthy: bool
    home: HomePublic
    mission: VehicleMissionPublic
    last_heard_s: Number
    last_heard_age_s: Number
    mission_id: int | None = Field(None, description="the mission it flies (0: an ad-hoc formation or goto)")
    messages: list[StatusText] = Field(..., description="its last five STATUSTEXTs")


class Outcome(BaseModel):
    ok: bool
    error: str | None = None


class FleetCommandPublic(BaseModel):
    action: str
    outcomes: dict[str, Outcome] = Field(..., description="sysid -> what came of the command on it")


class HealthPublic(BaseModel):
    status: Literal["ok"]
    vehicles: int
    vehicles_connected: int
    vehicles_ready: int
    missions_active: int


class AuditEntryPublic(BaseModel):
    at: str = Field(..., description="ISO 8601")
    officer: str
    action: str
    target: str
    detail: dict[str, Any] | list[Any] | None
    outcome: str


class RevokedPublic(BaseModel):
    revoked: str


class DustComparisonPublic(Public):
    """Before/after PM2.5 maps on a common grid, and their difference."""


class WatershedEvaluationPublic(Public):
    watershed: str
    missions: list[int]
    evaluation: dict[str, Any] = Field(..., description="per-site and overall water-quality classes (GB 3838)")


class TelemetryMission(BaseModel):
    id: int
    progress: float


class TelemetryAlert(BaseModel):
    seq: int
    time: str
    mission_id: int | None
    vehicle: int
    kind: str
    message: str


class TelemetryMessage(BaseModel):
    """One message of WS /api/v1/telemetry."""

    time_s: float = Field(..., description="the GCS clock")
    vehicles: list[VehiclePublic]
    missions: list[TelemetryMission] = Field(..., description="the missions in flight")
    alerts: list[TelemetryAlert] = Field(..., description="alerts raised since the last message")
