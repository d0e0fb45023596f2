"""A request body limit, enforced before the body is parsed.

Without it a 6 MB site list was read and parsed in full before the 100-site cap could refuse it.
A declared Content-Length above the limit is answered at once, without reading a byte; a chunked
body is counted as it arrives and cut off as soon as it passes the limit. Plain ASGI, like the
metrics middleware, so it costs nothing per request beyond a header lookup.
"""

from __future__ import annotations

import json

from starlette.exceptions import HTTPException

DEFAULT_MAX_BODY_BYTES = 1 << 20  # 1 MiB: a 1,000-vertex polygon is ~50 kB of JSON


class BodyTooLarge(HTTPException):
    """Raised from receive(): an HTTPException, so the framework's body reader passes it on (any other
    error there becomes a 400) and the app's handler answers it as {"detail": ...}."""

    def __init__(self, received: int, limit: int):
        super().__init__(413, f"request body passed {received} bytes, above the limit of {limit} bytes")


class BodyLimitMiddleware:
    def __init__(self, app, max_bytes: int = DEFAULT_MAX_BODY_BYTES) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def _refuse(self, send, what: str) -> None:
        body = json.dumps({"detail": f"request body {what}, above the limit of {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
                break
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send, f"is {declared} bytes")
            return
        received = 0
        started = False

        async def counted_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(received, self.max_bytes)
            return message

        async def tracked_send(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except BodyTooLarge:
            if started:  # the app answered before reading it all; nothing more can be said
                return
            await self._refuse(send, f"passed {received} bytes")
