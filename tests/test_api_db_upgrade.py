"""An older version's SQLite file opens with this version's models: missing columns are added,
rows are kept, and what cannot be added safely is refused with a clear error."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from sqlalchemy import Column, Integer, MetaData, Table, inspect, select

from api import db


def _old_missions_file(path: Path) -> None:
    # The missions table as session 1 made it: no sample_count, no first_setpoint_ms.
    con = sqlite3.connect(path)
    con.execute("""CREATE TABLE missions (id INTEGER PRIMARY KEY, kind VARCHAR(32), owner VARCHAR(80),
                   status VARCHAR(16), progress FLOAT, spec JSON, "plan" JSON, vehicle_progress JSON,
                   message TEXT, created_at DATETIME, updated_at DATETIME, started_at DATETIME,
                   finished_at DATETIME)""")
    con.execute("""INSERT INTO missions (id, kind, owner, status, progress, spec, "plan", vehicle_progress, message)
                   VALUES (7, 'water_sampling', 'ann', 'done', 1.0, '{}', '{}', '{}', '')""")
    con.commit()
    con.close()


def test_old_file_gets_the_new_columns_and_keeps_its_rows(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    _old_missions_file(path)
    engine = db.make_engine(f"sqlite:///{path}")
    cols = {c["name"] for c in inspect(engine).get_columns("missions")}
    assert {"sample_count", "first_setpoint_ms"} <= cols
    with db.session_factory(engine)() as s:
        m = s.execute(select(db.Mission)).scalar_one()
        assert (m.id, m.kind, m.status, m.sample_count, m.first_setpoint_ms) == (7, "water_sampling", "done", 0, None)
    assert db.add_missing_columns(engine) == []  # nothing left to add the second time
    engine.dispose()


def test_a_column_without_default_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "other.db"
    engine = db.make_engine(f"sqlite:///{path}")
    meta = MetaData()
    Table("audit", meta, Column("id", Integer, primary_key=True), Column("must_have", Integer, nullable=False))
    monkeypatch.setattr(db.Base, "metadata", meta)
    with pytest.raises(db.SchemaError, match="audit lacks column must_have"):
        db.add_missing_columns(engine)
    engine.dispose()
