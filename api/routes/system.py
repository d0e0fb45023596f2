"""Health and metrics, at the service's root (where probes and Prometheus look)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from ..deps import MetricsReader, ServiceDep
from ..responses import errors, media
from ..schemas import HealthPublic

router = APIRouter(tags=["system"])


@router.get("/healthz")
async def healthz(svc: ServiceDep) -> HealthPublic:
    return svc.health()


@router.get("/metrics", response_class=Response,
            responses={**media("text/plain", "Prometheus exposition"), **errors(401)})
async def metrics(_who: MetricsReader, svc: ServiceDep) -> Response:
    """Prometheus exposition; an officer's token or the scrape token (`--metrics-token`) opens it."""
    now = svc.gcs.now()
    svc.metrics.vehicles.set(sum(1 for v in svc.gcs.vehicles() if now - v.last_heard_s < 3.0))
    svc.metrics.missions_active.set(len(svc.running))
    return Response(svc.metrics.render(), media_type="text/plain; version=0.0.4")
