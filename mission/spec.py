"""Mission requests as officers write them (JSON), validated field by field.

Pydantic does the field checks (types, ranges, enums) so every bad request names the field
that is wrong; geometry and fleet checks come after, in `mission.planner`, against the live fleet.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from gcs.networks import MAX_VEHICLE_ID

# A count, or a list of vehicle ids: with several MAVLink networks (gcs.networks) an id is the
# network's sysid_offset + the vehicle's system id, so ids go past MAVLink's 255.
MAX_MISSION_VEHICLES = 1000
VehicleId = Annotated[int, Field(ge=1, le=MAX_VEHICLE_ID)]
VehicleSelection = (Annotated[int, Field(ge=1, le=MAX_MISSION_VEHICLES)]
                    | Annotated[list[VehicleId], Field(max_length=MAX_MISSION_VEHICLES)])


def _type_required(schema: dict[str, Any]) -> None:
    # `type` has a default for Python callers, but the API tells the kinds apart by it (a
    # discriminated union), so the published schema must require it.
    required = schema.setdefault("required", [])
    if "type" not in required:
        required.append("type")


def _patrol_schema(schema: dict[str, Any]) -> None:
    _type_required(schema)
    # exactly one of area / route, as the model validator checks (an explicit null counts as absent)
    schema["oneOf"] = [{"required": [key], "properties": {key: {"type": "object"}}} for key in ("area", "route")]


class MissionBase(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_type_required)

    name: str = Field("", max_length=120, description="free text shown in listings")
    vehicles: VehicleSelection = Field(
        ..., description="a count (that many available vehicles, lowest ids first) or a list of vehicle ids")
    altitude_m: float = Field(20.0, description="work altitude above home, metres")
    speed_mps: float = Field(8.0, description="cruise speed, m/s")

    @model_validator(mode="after")
    def _distinct_ids(self):
        if isinstance(self.vehicles, list):
            if not self.vehicles:
                raise ValueError("vehicles: give a count or at least one vehicle id")
            if len(set(self.vehicles)) != len(self.vehicles):
                raise ValueError("vehicles: the list repeats a vehicle id")
        return self


class PatrolSpec(MissionBase):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_patrol_schema)

    type: Literal["patrol"] = "patrol"
    area: dict[str, Any] | None = Field(None, description="GeoJSON Polygon (lon/lat) whose perimeter is patrolled")
    route: dict[str, Any] | None = Field(None, description="GeoJSON LineString (lon/lat) patrolled back and forth")
    laps: int = Field(1, ge=1, le=20)
    formation: Literal["line", "wedge", "column", "circle", "grid"] = "wedge"
    spacing_m: float = Field(8.0, ge=3.0, le=50.0, description="distance between formation slots")
    sensor_radius_m: float = Field(25.0, gt=0, le=200.0, description="camera footprint radius for coverage")
    avoidance: Literal["filter", "mpc"] = Field(
        "filter", description="filter: the formation law through the D-CBF safety filter; mpc: the "
                              "event-triggered DCBF-MPC plans each UAV around the map, the intruders and each "
                              "other, the filter guarding")

    @model_validator(mode="after")
    def _area_or_route(self):
        if (self.area is None) == (self.route is None):
            raise ValueError("patrol: give exactly one of 'area' (Polygon) or 'route' (LineString)")
        return self


class DustSpec(MissionBase):
    type: Literal["dust_monitoring"] = "dust_monitoring"
    area: dict[str, Any] = Field(..., description="GeoJSON Polygon (lon/lat) to survey")
    phase: Literal["before", "after"] = "before"
    spacing_m: float = Field(25.0, ge=5.0, le=200.0, description="distance between survey lines")
    cell_m: float = Field(10.0, ge=2.0, le=100.0, description="grid cell of the evaluated map")
    compare_with: int | None = Field(None, ge=1, le=2**31 - 1,
                                     description="id of the 'before' survey this 'after' survey compares to")


class WaterSpec(MissionBase):
    type: Literal["water_sampling"] = "water_sampling"
    sites: dict[str, Any] = Field(
        ..., description="GeoJSON MultiPoint, or FeatureCollection of Points with an integer 'id' property")
    period: Literal["flood", "normal", "dry"] = "normal"
    watershed: str = Field("default", min_length=1, max_length=80, pattern=r"^[A-Za-z0-9_.-]+$")
    hover_s: float = Field(3.0, ge=1.0, le=60.0, description="hover while the sampler fills")
    waterbody: Literal["river", "lake"] = "river"
    altitude_m: float = Field(5.0, description="sampling altitude above home, metres")


MissionSpec = Annotated[PatrolSpec | DustSpec | WaterSpec, Field(discriminator="type")]
KINDS = ("patrol", "dust_monitoring", "water_sampling")
