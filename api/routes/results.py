"""Results and exports: a mission's evaluation, its map (PNG) and GeoJSON, its QGroundControl
plans; dust comparisons; watershed evaluations."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from mission.plan import qgc_plan

from ..deps import Observer, ServiceDep
from ..errors import NotFound
from ..responses import MAX_SYSID, READ, MissionId, MissionRef, WatershedName, errors, media

router = APIRouter(prefix="/api/v1", tags=["results"])


@router.get("/missions/{mission_id}/result", responses=errors(*READ, 404, 409))
def mission_result(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> dict:
    return svc.reads.result(mission_id)


@router.get("/missions/{mission_id}/result/map.png", response_class=Response,
            responses={**media("image/png", "the evaluated map", binary=True), **errors(*READ, 404, 409)})
def mission_map(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> Response:
    media_type, data = svc.reads.artifact(mission_id, "map.png")
    return Response(data, media_type=media_type)


@router.get("/missions/{mission_id}/result.geojson", response_class=Response,
            responses={**media("application/geo+json", "samples and the map as GeoJSON"),
                       **errors(*READ, 404, 409)})
def mission_geojson(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> Response:
    media_type, data = svc.reads.artifact(mission_id, "result.geojson")
    return Response(data, media_type=media_type)


@router.get("/missions/{mission_id}/plan", tags=["missions"], response_class=JSONResponse,
            responses=errors(*READ, 404))
def mission_plan(mission_id: MissionId, _who: Observer, svc: ServiceDep,
                 vehicle: Annotated[int | None, Query(ge=1, le=MAX_SYSID)] = None) -> Response:
    plan = svc.reads.plan(mission_id)
    if vehicle is not None:
        if vehicle not in plan.sysids:
            raise NotFound(f"vehicle {vehicle} does not fly mission {mission_id} "
                           f"(its vehicles: {', '.join(map(str, plan.sysids))})")
        body = qgc_plan(plan.leg(vehicle), plan.frame)
        return Response(json.dumps(body, indent=2), media_type="application/json", headers={
            "Content-Disposition": f'attachment; filename="mission{mission_id}-vehicle{vehicle}.plan"'})
    body = {"mission": mission_id, "vehicles": {str(leg.sysid): qgc_plan(leg, plan.frame) for leg in plan.legs}}
    return JSONResponse(body)


@router.get("/dust/comparison", responses=errors(*READ, 404, 409))
async def dust_comparison(before: MissionRef, after: MissionRef, _who: Observer, svc: ServiceDep) -> dict:
    return (await svc.reads.dust_comparison(before, after)).result


@router.get("/dust/comparison.png", response_class=Response,
            responses={**media("image/png", "before, after and difference maps", binary=True),
                       **errors(*READ, 404, 409)})
async def dust_comparison_png(before: MissionRef, after: MissionRef, _who: Observer, svc: ServiceDep) -> Response:
    media_type, data = (await svc.reads.dust_comparison(before, after)).artifacts["map.png"]
    return Response(data, media_type=media_type)


@router.get("/watersheds/{name}/evaluation", responses=errors(*READ, 404))
def watershed_evaluation(name: WatershedName, _who: Observer, svc: ServiceDep) -> dict:
    return svc.reads.watershed(name)
