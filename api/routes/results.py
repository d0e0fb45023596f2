"""Results and exports: a mission's evaluation, its map (PNG) and GeoJSON, its QGroundControl
plans; dust comparisons; watershed evaluations."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from ..deps import Observer, ServiceDep
from ..plan_export import PLAN_MEDIA_TYPE, plan_filename, plans_zip, vehicle_plan
from ..responses import MAX_SYSID, READ, MissionId, MissionRef, WatershedName, errors, media
from ..schemas import DustComparisonPublic, MissionResultPublic, WatershedEvaluationPublic

router = APIRouter(prefix="/api/v1", tags=["results"])


@router.get("/missions/{mission_id}/result", responses=errors(*READ, 404, 409))
def mission_result(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> MissionResultPublic:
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


@router.get("/missions/{mission_id}/plan", tags=["missions"], response_class=Response,
            responses={200: {"description": "the vehicle's QGroundControl .plan (JSON, as an attachment)",
                             "content": {PLAN_MEDIA_TYPE: {"schema": {"type": "object"}}}},
                       **errors(400, *READ, 404)})
def mission_plan(mission_id: MissionId, _who: Observer, svc: ServiceDep,
                 vehicle: Annotated[int | None, Query(ge=1, le=MAX_SYSID, description="the vehicle's id")] = None
                 ) -> Response:
    """One vehicle's plan; without `vehicle` a 400 (every vehicle's plan is `plans.zip`)."""
    data = vehicle_plan(svc.reads.plan(mission_id), mission_id, vehicle)
    return Response(data, media_type=PLAN_MEDIA_TYPE,
                    headers={"Content-Disposition": f'attachment; filename="{plan_filename(mission_id, vehicle)}"'})


@router.get("/missions/{mission_id}/plans.zip", tags=["missions"], response_class=Response,
            responses={**media("application/zip", "every vehicle's .plan, one file each", binary=True),
                       **errors(*READ, 404)})
def mission_plans_zip(mission_id: MissionId, _who: Observer, svc: ServiceDep) -> Response:
    data = plans_zip(svc.reads.plan(mission_id), mission_id)
    return Response(data, media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="mission{mission_id}-plans.zip"'})


@router.get("/dust/comparison", responses=errors(*READ, 404, 409))
async def dust_comparison(before: MissionRef, after: MissionRef, _who: Observer,
                          svc: ServiceDep) -> DustComparisonPublic:
    return (await svc.reads.dust_comparison(before, after)).result


@router.get("/dust/comparison.png", response_class=Response,
            responses={**media("image/png", "before, after and difference maps", binary=True),
                       **errors(*READ, 404, 409)})
async def dust_comparison_png(before: MissionRef, after: MissionRef, _who: Observer, svc: ServiceDep) -> Response:
    media_type, data = (await svc.reads.dust_comparison(before, after)).artifacts["map.png"]
    return Response(data, media_type=media_type)


@router.get("/watersheds/{name}/evaluation", responses=errors(*READ, 404))
def watershed_evaluation(name: WatershedName, _who: Observer, svc: ServiceDep) -> WatershedEvaluationPublic:
    return svc.reads.watershed(name)
