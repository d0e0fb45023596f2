"""Persistence: SQLAlchemy 2 models and the engine (SQLite with WAL by default, PostgreSQL by URL).

What is stored is what a restart must not lose: officers (hashed tokens), missions with their
spec, plan and per-vehicle progress, every payload sample as it arrives, evaluated results and
their artefacts (PNG, GeoJSON), and an audit entry for every command an officer gave.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Enum,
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
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, sessionmaker

from .status import MissionStatus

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
    # stored as the enumeration's value in a VARCHAR(16), as before it was one (no migration)
    status: Mapped[MissionStatus] = mapped_column(
        Enum(MissionStatus, native_enum=False, length=16, create_constraint=False,
             values_callable=lambda e: [m.value for m in e]), index=True)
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
    """Engine with the schema brought to this version's (migrate()); SQLite gets WAL (readers never
    block the mission writer)."""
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
    migrate(engine)
    return engine


class SchemaError(RuntimeError):
    """The database has a schema this version cannot use as it is."""


MIGRATIONS = Path(__file__).resolve().parent / "migrations"


def _alembic_config(connection: Connection) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["connection"] = connection
    return cfg


def legacy_revision(connection: Connection) -> str | None:
    """The migration a database made before Alembic (no alembic_version table) stands at, from the tables
    and columns it has; None for an empty database. Releases before Alembic created the tables of their
    models and added missing columns by hand, in the order of the revisions 0001-0004."""
    insp = inspect(connection)
    tables = set(insp.get_table_names())
    if "missions" not in tables:
        return None
    columns = {c["name"] for c in insp.get_columns("missions")}
    if "first_setpoint_ms" not in columns:
        return "0001"
    if "sample_count" not in columns:
        return "0002"
    if "param_originals" not in tables:
        return "0003"
    return "0004"


@contextlib.contextmanager
def _migration_lock(connection: Connection) -> Iterator[None]:
    """One migrating process at a time (a service and an `officer add` may start together): an advisory
    lock on PostgreSQL, a file lock beside a SQLite file."""
    url = connection.engine.url
    if connection.dialect.name == "postgresql":
        connection.execute(text("SELECT pg_advisory_xact_lock(727172)"))  # held until the transaction ends
        yield
    elif connection.dialect.name == "sqlite" and url.database not in (None, "", ":memory:"):
        with open(f"{url.database}.migrate-lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    else:
        yield


def _known(script: ScriptDirectory, revision: str) -> bool:
    try:
        return script.get_revision(revision) is not None
    except CommandError:
        return False


def migrate(engine: Engine) -> list[str]:
    """Upgrade the database to the newest migration (api/migrations): an empty one is created, one made
    before Alembic is first stamped with the revision its tables show (legacy_revision), one made by a
    newer version is refused. Returns the revisions applied."""
    script = ScriptDirectory.from_config(_alembic_config(None))  # type: ignore[arg-type]
    head = script.get_current_head()
    with engine.begin() as conn, _migration_lock(conn):
        cfg = _alembic_config(conn)
        current = MigrationContext.configure(conn).get_current_revision()
        if current is None:
            current = legacy_revision(conn)
            if current is not None:
                command.stamp(cfg, current)
        elif not _known(script, current):
            raise SchemaError(f"the database is at schema revision {current}, which this version does not know "
                              f"(its newest is {head}): it was made by a newer version")
        if current == head:
            return []
        applied = [r.revision for r in script.iterate_revisions(head, current)][::-1]
        command.upgrade(cfg, "head")
    return applied


def session_factory(engine: Engine) -> sessionmaker:
    return sessionmaker(engine, expire_on_commit=False)
