"""The dependencies every route takes: the service, and the officer behind the request.

The bearer scheme is declared in OpenAPI (so Swagger UI's Authorize button sends it); the header
itself is read by Service.authenticate, so a missing or malformed one gets its own message instead
of HTTPBearer's generic 403.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPBearer

from .auth import AuthError, Principal
from .service import Service

bearer = HTTPBearer(auto_error=False, scheme_name="officerToken",
                    description="an officer's token (`uavcluster officer add NAME --role commander`)")


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def principal(request: Request, svc: ServiceDep, _scheme: Annotated[object, Security(bearer)] = None
                    ) -> Principal:
    return svc.authenticate(request.headers.get("authorization"))


async def commander(who: Annotated[Principal, Depends(principal)]) -> Principal:
    if not who.may_command:
        raise AuthError(403, f"officer {who.name!r} is an observer: commanding needs the commander role")
    return who


async def metrics_reader(request: Request, svc: ServiceDep,
                         _scheme: Annotated[object, Security(bearer)] = None) -> str:
    """/metrics opens to an officer's token or to the scrape token of --metrics-token (which opens
    nothing else); the name of who reads."""
    token = svc.settings.metrics_token
    header = request.headers.get("authorization") or ""
    scheme, _, given = header.partition(" ")
    if token and scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), token.encode()):
        return "metrics-token"
    return svc.authenticate(header or None).name


Observer = Annotated[Principal, Depends(principal)]
MetricsReader = Annotated[str, Depends(metrics_reader)]
Commander = Annotated[Principal, Depends(commander)]
