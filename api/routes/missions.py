"""Missions: create, list, read, abort, resume."""

from __future__ import annotations

import asyncio
from typing import Annotated, Literal

from fastapi import APIRouter, Query

from mission.spec import KINDS

from ..deps import Commander, Observer, ServiceDep
from ..responses import COMMAND, MAX_ROW_ID, READ, MissionId, errors
from ..schemas import MissionCreate, MissionPublic
from ..status import MissionStatus

router = APIRouter(prefix="/api/v1", tags=["missions"])


@router.post("/missions", status_code=201, responses=errors(*COMMAND, 503))
async def create_mission(spec: MissionCreate, who: Commander, svc: ServiceDep) -> MissionPublic:
    return await svc.missions.submit(spec, who, asyncio.get_running_loop().time())


@router.get("/missions", responses=errors(*READ))
def list_missions(_who: Observer, svc: ServiceDep, status: MissionStatus | None = None,
                  type: Literal[KINDS] | None = None,
                  limit: Annotated[int, Query(ge=1, le=500)] = 50,
                  offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID)] = 0) -> list[MissionPublic]:
    return svc.reads.list_missions(status, type, limit, offset)


@router.get("/missions/{mission_id}", responses=errors(*READ, 404))
def get_mission(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> MissionPublic:
    return svc.reads.mission_dict(mission_id)


@router.post("/missions/{mission_id}/abort", responses=errors(401, 403, 404, 409, 422))
async def abort_mission(mission_id: MissionId, who: Commander, svc: ServiceDep) -> MissionPublic:
    return await svc.missions.abort(mission_id, who)


@router.post("/missions/{mission_id}/resume", responses=errors(401, 403, 404, 409, 422, 503))
async def resume_mission(mission_id: MissionId, who: Commander, svc: ServiceDep) -> MissionPublic:
    return await svc.missions.resume(mission_id, who, asyncio.get_running_loop().time())
