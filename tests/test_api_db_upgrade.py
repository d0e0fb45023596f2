"""Schema migrations (Alembic, api/migrations): a database made by an earlier release upgrades with its
rows kept, on SQLite and on PostgreSQL; the newest revision is exactly the models; a database from a
newer version is refused."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, inspect, select, text

from api import db

# The first release's tables as its create_all made them (before first_setpoint_ms, sample_count and
# param_originals), in SQL both databases take.
FIRST_RELEASE_DDL = [
    """CREATE TABLE officers (id INTEGER NOT NULL PRIMARY KEY, name VARCHAR(80) NOT NULL, role VARCHAR(16) NOT NULL,
       token_hash VARCHAR(64) NOT NULL, revoked BOOLEAN NOT NULL, created_at TIMESTAMPTZ NOT NULL, UNIQUE (name))""",
    "CREATE UNIQUE INDEX ix_officers_token_hash ON officers (token_hash)",
    """CREATE TABLE missions (id INTEGER NOT NULL PRIMARY KEY, kind VARCHAR(24) NOT NULL, owner VARCHAR(80) NOT NULL,
       status VARCHAR(16) NOT NULL, progress FLOAT NOT NULL, spec JSON NOT NULL, plan JSON,
       vehicle_progress JSON NOT NULL, message TEXT NOT NULL, created_at TIMESTAMPTZ NOT NULL,
       updated_at TIMESTAMPTZ NOT NULL, started_at TIMESTAMPTZ, finished_at TIMESTAMPTZ)""",
    "CREATE INDEX ix_missions_status ON missions (status)",
    """CREATE TABLE samples (id INTEGER NOT NULL PRIMARY KEY, mission_id INTEGER NOT NULL REFERENCES missions (id),
       vehicle_id INTEGER NOT NULL, time_s FLOAT NOT NULL, name VARCHAR(16) NOT NULL, value FLOAT NOT NULL,
       north_m FLOAT NOT NULL, east_m FLOAT NOT NULL, down_m FLOAT NOT NULL, site_id INTEGER)""",
    "CREATE INDEX ix_samples_mission_id ON samples (mission_id)",
    """CREATE TABLE results (mission_id INTEGER NOT NULL PRIMARY KEY REFERENCES missions (id), result JSON NOT NULL,
       created_at TIMESTAMPTZ NOT NULL)""",
    """CREATE TABLE artifacts (mission_id INTEGER NOT NULL REFERENCES missions (id), name VARCHAR(40) NOT NULL,
       media_type VARCHAR(40) NOT NULL, data BYTEA NOT NULL, PRIMARY KEY (mission_id, name))""",
    """CREATE TABLE audit (id INTEGER NOT NULL PRIMARY KEY, at TIMESTAMPTZ NOT NULL, officer VARCHAR(80) NOT NULL,
       action VARCHAR(40) NOT NULL, target VARCHAR(120) NOT NULL, detail JSON NOT NULL, outcome TEXT NOT NULL)""",
]


def _first_release_database(url: str) -> None:
    engine = create_engine(url)
    now = dt.datetime(2026, 12, 13, 12, 0, tzinfo=dt.UTC)
    with engine.begin() as conn:
        for ddl in FIRST_RELEASE_DDL:
            if engine.dialect.name == "sqlite":
                ddl = ddl.replace("BYTEA", "BLOB").replace("TIMESTAMPTZ", "DATETIME")
            conn.execute(text(ddl))
        conn.execute(text("INSERT INTO officers VALUES (1, 'ann', 'commander', :h, false, :t)"),
                     {"h": "a" * 64, "t": now})
        conn.execute(text("""INSERT INTO missions (id, kind, owner, status, progress, spec, plan, vehicle_progress,
                             message, created_at, updated_at) VALUES (7, 'water_sampling', 'ann', 'done', 1.0,
                             :spec, NULL, '{}', '', :t, :t)"""), {"spec": json.dumps({"type": "water_sampling"}),
                                                                  "t": now})
        for k in range(3):
            conn.execute(text("INSERT INTO samples VALUES (:id, 7, 1, :t, 'pH', 7.1, 1.0, 2.0, -5.0, 9)"),
                         {"id": k + 1, "t": float(k)})
    engine.dispose()


def _sqlite(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'uavcluster.db'}"


def _model_diff(engine) -> list:
    with engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn), db.Base.metadata)


BACKENDS: dict[str, Callable] = {"sqlite": lambda request, tmp_path: _sqlite(tmp_path),
                                 "postgresql": lambda request, tmp_path: request.getfixturevalue("postgresql_url")}


@pytest.fixture(params=sorted(BACKENDS))
def empty_url(request, tmp_path) -> str:
    return BACKENDS[request.param](request, tmp_path)


def test_a_first_release_database_upgrades_and_keeps_its_rows(empty_url: str) -> None:
    _first_release_database(empty_url)
    engine = db.make_engine(empty_url)
    try:
        with engine.connect() as conn:
            assert MigrationContext.configure(conn).get_current_revision() == "0004"
        cols = {c["name"] for c in inspect(engine).get_columns("missions")}
        assert {"sample_count", "first_setpoint_ms"} <= cols
        assert "param_originals" in inspect(engine).get_table_names()
        with db.session_factory(engine)() as s:
            m = s.execute(select(db.Mission)).scalar_one()
            # the migration filled the new count from the rows already there
            assert (m.id, m.kind, m.status, m.sample_count, m.first_setpoint_ms) == (7, "water_sampling", "done", 3,
                                                                                    None)
            assert s.execute(select(db.Officer.name)).scalar_one() == "ann"
            assert len(s.execute(select(db.Sample)).all()) == 3
        assert _model_diff(engine) == []  # upgraded, it is exactly the models
        assert db.migrate(engine) == []  # nothing left to do the second time
    finally:
        engine.dispose()


def test_a_new_database_is_the_models_at_the_newest_revision(empty_url: str) -> None:
    engine = db.make_engine(empty_url)
    try:
        assert _model_diff(engine) == []
        with engine.connect() as conn:
            assert MigrationContext.configure(conn).get_current_revision() == "0004"
    finally:
        engine.dispose()


def test_the_previous_release_database_is_adopted_without_changes(tmp_path: Path) -> None:
    # The release before Alembic made its schema with create_all (all of today's tables), no version table.
    url = _sqlite(tmp_path)
    engine = create_engine(url)
    db.Base.metadata.create_all(engine)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO param_originals VALUES (1, 1, 'RTL_RETURN_ALT', 30.0, 9, '2026-12-16')"))
    assert db.migrate(engine) == []  # stamped at the newest revision: nothing to apply
    with engine.connect() as conn:
        assert MigrationContext.configure(conn).get_current_revision() == "0004"
        assert conn.execute(text("SELECT value FROM param_originals")).scalar_one() == 30.0
    engine.dispose()


def test_a_database_of_a_newer_version_is_refused(tmp_path: Path) -> None:
    url = _sqlite(tmp_path)
    db.make_engine(url).dispose()
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    with pytest.raises(db.SchemaError, match="revision 0099, which this version does not know"):
        db.migrate(engine)
    engine.dispose()
