"""The audit log: every command an officer gave (mission changes, fleet commands, revocations),
who gave it and what came of it, kept in the database."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from .auth import Principal
from .db import AuditEntry
from .records import json_safe


class AuditLog:
    def __init__(self, sessions: sessionmaker):
        self.sessions = sessions

    def record(self, who: Principal | str, action: str, target: str, detail: dict, outcome: str) -> None:
        with self.sessions() as s:
            s.add(AuditEntry(officer=who if isinstance(who, str) else who.name, action=action, target=target,
                             detail=json_safe(detail), outcome=outcome))
            s.commit()

    def entries(self, limit: int) -> list[dict]:
        """The newest `limit` entries, newest first."""
        with self.sessions() as s:
            rows = s.scalars(select(AuditEntry).order_by(AuditEntry.id.desc()).limit(limit)).all()
            return [{"at": r.at.isoformat(), "officer": r.officer, "action": r.action, "target": r.target,
                     "detail": r.detail, "outcome": r.outcome} for r in rows]
