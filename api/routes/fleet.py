"""The fleet: vehicles' state and group commands."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import Commander, Observer, ServiceDep
from ..responses import COMMAND, READ, VehicleId, errors
from ..schemas import FleetCommandCreate, FleetCommandPublic, VehiclePublic

router = APIRouter(prefix="/api/v1", tags=["fleet"])


@router.get("/vehicles", responses=errors(401))
async def list_vehicles(_who: Observer, svc: ServiceDep) -> list[VehiclePublic]:
    return svc.vehicles()


@router.get("/vehicles/{vehicle_id}", responses=errors(*READ, 404))
async def get_vehicle(vehicle_id: VehicleId, _who: Observer, svc: ServiceDep) -> VehiclePublic:
    return svc.vehicle_snapshot(vehicle_id)


@router.post("/fleet/commands", responses=errors(*COMMAND, 404, 503))
async def fleet_command(cmd: FleetCommandCreate, who: Commander, svc: ServiceDep) -> FleetCommandPublic:
    outcomes = await svc.fleet.command(cmd.action, cmd.vehicles, who, **cmd.parameters())
    return {"action": cmd.action, "outcomes": {str(s): o for s, o in outcomes.items()}}
