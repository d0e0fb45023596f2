"""What the OpenAPI document promises about errors, ids and media types, in one place.

Every error the service answers is {"detail": "<what is wrong>"} (ServiceError, AuthError, request
validation, the body limit), so each operation declares that one body under every status it can
return. Ids are bounded in the schema so that a value no database column can hold (SQLite stores
64-bit integers, PostgreSQL's INTEGER 32-bit) is refused as a 422 before any query is made.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path, Query
from pydantic import BaseModel, Field

from gcs.networks import MAX_VEHICLE_ID

MAX_ROW_ID = 2**31 - 1  # PostgreSQL INTEGER; SQLite's 64-bit rowid holds it too
# A vehicle id is its network's sysid_offset + its MAVLink system id (gcs.networks): past 255 with several networks.
MAX_SYSID = MAX_VEHICLE_ID

MissionId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="mission id")]
VehicleId = Annotated[int, Path(ge=1, le=MAX_SYSID,
                                description="vehicle id: its network's sysid_offset + its MAVLink system id")]
MissionRef = Annotated[int, Query(ge=1, le=MAX_ROW_ID, description="mission id")]
OfficerName = Annotated[str, Path(min_length=1, max_length=80, description="officer name")]
WatershedName = Annotated[str, Path(min_length=1, max_length=80, pattern=r"^[A-Za-z0-9_.-]+$")]  # as WaterSpec


class ErrorBody(BaseModel):
    detail: str = Field(..., description="what is wrong, in words an officer can act on")


_WHY = {
    400: "malformed JSON body",
    401: "missing, malformed, unknown or revoked bearer token",
    403: "the officer is an observer; this needs the commander role",
    404: "no such mission, vehicle or watershed",
    409: "the mission or vehicle is not in a state that allows this",
    413: "request body above the service's size limit",
    422: "a field is out of range or the request cannot be flown (geometry, fence, range, fleet)",
    503: "the fleet frame is unknown (no vehicle has reported a home position yet), or the planning worker "
         "stopped during the request",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The `responses=` of an operation that can answer these error statuses."""
    return {code: {"model": ErrorBody, "description": _WHY[code]} for code in codes}


def media(media_type: str, description: str, binary: bool = False) -> dict[int | str, dict[str, Any]]:
    """A 200 response that is not JSON (PNG, GeoJSON, Prometheus text)."""
    schema = {"type": "string", "format": "binary"} if binary else {"type": "string"}
    return {200: {"description": description, "content": {media_type: {"schema": schema}}}}


READ = (401, 422)  # every authenticated read: bad token, parameter out of range
COMMAND = (400, 401, 403, 413, 422)  # every commander write with a JSON body
