"""Domain errors the services raise, and the one table that maps them to HTTP statuses.

The services say what went wrong in the domain's terms (no such thing, not in a state that
allows it, refused as it stands, not possible yet); only `http_status` knows which HTTP status
each is answered with, and app.py registers the one handler that uses it.
"""

from __future__ import annotations


class ServiceError(Exception):
    """An error the client caused or can act on; `message` is said to the client as it is."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class Invalid(ServiceError):
    """The request lacks what it needs or combines what cannot go together."""


class NotFound(ServiceError):
    """No such mission, vehicle, officer, result or watershed."""


class Conflict(ServiceError):
    """The mission or vehicle is not in a state that allows this (yet)."""


class Rejected(ServiceError):
    """The request is well formed but cannot be flown or evaluated as it stands."""


class Unavailable(ServiceError):
    """The service cannot answer this now (the fleet frame is not known yet)."""


HTTP_STATUS: dict[type[ServiceError], int] = {Invalid: 400, NotFound: 404, Conflict: 409, Rejected: 422,
                                              Unavailable: 503}


def http_status(exc: ServiceError) -> int:
    """The HTTP status of a domain error (its nearest mapped class; 400 for a bare ServiceError)."""
    for cls in type(exc).__mro__:
        if cls in HTTP_STATUS:
            return HTTP_STATUS[cls]
    return 400
