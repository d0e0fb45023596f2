"""Persistence: SQLAlchemy 2 models and the engine (SQLite with WAL by default, PostgreSQL by URL).

What is stored is what a restart must not lose: officers (hashed tokens), missions with their
spec, plan and per-vehicle progress, every payload sample as it arrives, evaluated results and
their artefacts (PNG, GeoJSON), and an audit entry for every command an officer gave.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    create_engine,
    event,
    inspect,
    text,
)
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, sessionmaker

DEFAULT_DB_URL = "sqlite:///uavcluster.db"


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Officer(Base):
    __tablename__ = "officers"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(80), unique=True)
    role: Mapped[str] = mapped_column(String(16))  # commander | observer
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Mission(Base):
    __tablename__ = "missions"

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(24))  # patrol | dust_monitoring | water_sampling
    owner: Mapped[str] = mapped_column(String(80))
    # queued, planning, flying, evaluating, done, aborted, failed, interrupted
    status: Mapped[str] = mapped_column(String(16), index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)  # 0..1
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)  # the request as validated
    plan: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    vehicle_progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # sysid -> items reached
    sample_count: Mapped[int] = mapped_column(Integer, default=0)  # kept by the flush, not counted per read
    message: Mapped[str] = mapped_column(Text, default="")  # why it failed / was interrupted
    # Submission to the moment every vehicle accepted its mission / offboard setpoints, ms.
    first_setpoint_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    samples: Mapped[list[Sample]] = relationship(back_populates="mission", cascade="all, delete-orphan")


class Sample(Base):
    """One payload reading (PM2.5, a water indicator, a site id) or a track point, where it was taken."""

    __tablename__ = "samples"

    id: Mapped[int] = mapped_column(primary_key=True)
    mission_id: Mapped[int] = mapped_column(ForeignKey("missions.id"), index=True)
    vehicle_id: Mapped[int] = mapped_column(Integer)
    time_s: Mapped[float] = mapped_column(Float)  # GCS clock
    name: Mapped[str] = mapped_column(String(16))  # PM25, pH, COD, TP, NH3N, DO, SITE, TRACK
    value: Mapped[float] = mapped_column(Float)
    north_m: Mapped[float] = mapped_column(Float)
    east_m: Mapped[float] = mapped_column(Float)
    down_m: Mapped[float] = mapped_column(Float)
    site_id: Mapped[int | None] = mapped_column(Integer, nullable=True)

    mission: Mapped[Mission] = relationship(back_populates="samples")


class MissionResult(Base):
    __tablename__ = "results"

    mission_id: Mapped[int] = mapped_column(ForeignKey("missions.id"), primary_key=True)
    result: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Artifact(Base):
    """A rendered result file: map.png, result.geojson, ..."""

    __tablename__ = "artifacts"

    mission_id: Mapped[int] = mapped_column(ForeignKey("missions.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(40), primary_key=True)
    media_type: Mapped[str] = mapped_column(String(40))
    data: Mapped[bytes] = mapped_column(LargeBinary)


class AuditEntry(Base):
    __tablename__ = "audit"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    officer: Mapped[str] = mapped_column(String(80))
    action: Mapped[str] = mapped_column(String(40))  # mission.create, mission.abort, fleet.arm, ...
    target: Mapped[str] = mapped_column(String(120), default="")
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    outcome: Mapped[str] = mapped_column(Text, default="")


class ParamOriginal(Base):
    """A vehicle parameter as it was before a mission changed it, until it is put back: kept here so
    a service that dies mid-mission still restores the owner's value, not the mission's."""

    __tablename__ = "param_originals"

    sysid: Mapped[int] = mapped_column(Integer, primary_key=True)
    component: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(16), primary_key=True)
    value: Mapped[float] = mapped_column(Float)
    param_type: Mapped[int] = mapped_column(Integer)
    saved_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


def make_engine(url: str = DEFAULT_DB_URL) -> Engine:
    """Engine with the schema created; SQLite gets WAL (readers never block the mission writer)."""
    sqlite = url.startswith("sqlite")
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 15} if sqlite else {},
                           pool_pre_ping=not sqlite)
    if sqlite:
        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()
    Base.metadata.create_all(engine)
    add_missing_columns(engine)
    return engine


class SchemaError(RuntimeError):
    """The database has a table this version cannot use as it is."""


def add_missing_columns(engine: Engine) -> list[str]:
    """Bring tables made by an older version up to the models by adding the columns they lack
    (create_all only creates missing tables). Only additive, data-keeping changes: a new column
    must be nullable or have a scalar default, which existing rows then get. Returns the
    "table.column" names added."""
    insp = inspect(engine)
    added = []
    for table in Base.metadata.sorted_tables:
        have = {c["name"] for c in insp.get_columns(table.name)}
        for col in table.columns:
            if col.name in have:
                continue
            default = col.default.arg if col.default is not None and col.default.is_scalar else None
            if default is None and not col.nullable:
                raise SchemaError(f"table {table.name} lacks column {col.name}, which has no default to give "
                                  "existing rows; this database was made by an incompatible version")
            ddl = f"ALTER TABLE {table.name} ADD COLUMN {col.name} {col.type.compile(dialect=engine.dialect)}"
            if default is not None:
                quoted = "'" + default.replace("'", "''") + "'" if isinstance(default, str) else str(default)
                ddl += f" DEFAULT {quoted}"
            with engine.begin() as conn:
                conn.execute(text(ddl))
            added.append(f"{table.name}.{col.name}")
    return added


def session_factory(engine: Engine) -> sessionmaker:
    return sessionmaker(engine, expire_on_commit=False)
