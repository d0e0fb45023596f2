"""Every setting of `uavcluster serve` / `up` in one pydantic-settings object.

Each field is a `serve` flag (`--time-scale` is `time_scale`) and can be set in the environment as
`UAVCLUSTER_<FIELD>` (`UAVCLUSTER_DB`, `UAVCLUSTER_TIME_SCALE`, ...). A flag given on the command
line wins over the environment, which wins over the default. Lists (`connect`, `cors_origin`) are
comma-separated in the environment. `url` and `token` are the client side's (`uavcluster mission`).
"""

from __future__ import annotations

import argparse
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from .body_limit import DEFAULT_MAX_BODY_BYTES
from .db import DEFAULT_DB_URL

DEFAULT_GCS_URL = "udpin://0.0.0.0:14550"


def parse_origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise ValueError("expected LAT,LON,ALT") from exc
    return lat, lon, alt


def parse_vehicle_ids(text: str) -> frozenset[int]:
    from gcs.trust import parse_vehicle_ids as parse

    return parse(text)


def _comma_list(value):
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class UavClusterSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="UAVCLUSTER_", extra="ignore", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    db: str = DEFAULT_DB_URL
    connect: Annotated[list[str], NoDecode] = Field(default_factory=lambda: [DEFAULT_GCS_URL], min_length=1)
    time_scale: float = Field(1.0, gt=0.0, le=1000.0)
    origin: tuple[float, float, float] | None = None
    map: str | None = None
    geofence: str | None = None
    signing_key_file: str | None = None
    allow_vehicles: frozenset[int] | None = None  # None: serve 1-5, up 1..--vehicles
    max_range_m: float = Field(3000.0, gt=0.0)
    max_body_bytes: int = Field(DEFAULT_MAX_BODY_BYTES, ge=1)
    log_level: str = "warning"
    cors_origin: Annotated[list[str], NoDecode] = Field(default_factory=list)
    metrics_token: str | None = None
    tiles: str | None = None  # the web console's XYZ tile layer
    # the client's (`uavcluster mission`)
    url: str = "http://127.0.0.1:8000"
    token: str | None = None

    @field_validator("connect", "cors_origin", mode="before")
    @classmethod
    def _lists(cls, value):
        return _comma_list(value)

    @field_validator("tiles")
    @classmethod
    def _tiles(cls, value):
        if value is not None and (not value.startswith(("http://", "https://", "/"))
                                  or not all(part in value for part in ("{z}", "{x}", "{y}"))):
            raise ValueError("--tiles must be an http(s) URL (or a path on this service) with {z}, {x} and {y} "
                             f"in it, not {value!r}")
        return value

    @field_validator("origin", mode="before")
    @classmethod
    def _origin(cls, value):
        return parse_origin(value) if isinstance(value, str) else value

    @field_validator("allow_vehicles", mode="before")
    @classmethod
    def _vehicles(cls, value):
        return parse_vehicle_ids(value) if isinstance(value, str) else value

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> UavClusterSettings:
        """The flags given on the command line over the environment (a flag left out is None)."""
        given = {name: getattr(args, name) for name in cls.model_fields
                 if getattr(args, name, None) is not None}
        return cls(**given)
