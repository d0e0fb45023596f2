"""Officers and what they did: revoking a token, the audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ..deps import Commander, ServiceDep
from ..responses import OfficerName, errors
from ..schemas import AuditEntryPublic, RevokedPublic

router = APIRouter(prefix="/api/v1", tags=["system"])


@router.get("/audit", responses=errors(401, 403, 422))
def audit(_who: Commander, svc: ServiceDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100
          ) -> list[AuditEntryPublic]:
    return svc.audit.entries(limit)


@router.post("/officers/{name}/revoke", responses=errors(401, 403, 404, 422))
def revoke_officer(name: OfficerName, who: Commander, svc: ServiceDep) -> RevokedPublic:
    """Revoke an officer's token at once: its requests get 401 and its telemetry sockets close."""
    svc.revoke(name, who)
    return {"revoked": name}
