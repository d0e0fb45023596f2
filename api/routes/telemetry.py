"""The telemetry WebSocket: the fleet, the missions in flight and new alerts, pushed at a rate."""

from __future__ import annotations

import asyncio
import math

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from ..auth import AuthError
from ..service import Service

router = APIRouter(prefix="/api/v1", tags=["fleet"])
WS_AUTH_CHECK_S = 0.25  # with the 0.5 s token cache: a revoked socket closes within 0.75 s


async def _wait_authorised(ws: WebSocket, svc: Service, header: str | None, period_s: float) -> bool:
    """Wait period_s, checking the socket's token every WS_AUTH_CHECK_S: a token revoked meanwhile
    closes the socket (4401, the WebSocket twin of HTTP 401) instead of streaming on. False if closed."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + period_s
    while True:
        try:
            svc.authenticate(header)
        except AuthError as exc:
            await ws.close(code=4401, reason=exc.message[:120])
            return False
        left = deadline - loop.time()
        if left <= 0:
            return True
        await asyncio.sleep(min(left, WS_AUTH_CHECK_S))


def telemetry_message(svc: Service, alerts: list[dict]) -> dict:
    return {"time_s": svc.gcs.now(), "vehicles": svc.vehicles(),
            "missions": [{"id": mid, "progress": fraction} for mid, fraction in svc.missions.progress().items()],
            "alerts": alerts}


@router.websocket("/telemetry")
async def telemetry(ws: WebSocket, token: str | None = None, rate_hz: float = 2.0):
    svc: Service = ws.app.state.service
    header = ws.headers.get("authorization") or (f"Bearer {token}" if token else None)
    try:
        svc.authenticate(header)
    except AuthError as exc:
        await ws.close(code=1008, reason=exc.message)
        return
    await ws.accept()
    rate = min(max(rate_hz, 0.2), 20.0) if math.isfinite(rate_hz) else 2.0
    seen = svc.alerts[-1]["seq"] if svc.alerts else 0  # alerts raised from now on
    try:
        while True:
            fresh = svc.alerts_since(seen)
            seen = fresh[-1]["seq"] if fresh else seen
            await ws.send_json(telemetry_message(svc, fresh))
            if not await _wait_authorised(ws, svc, header, 1.0 / rate):
                return
    except (WebSocketDisconnect, RuntimeError):
        return
