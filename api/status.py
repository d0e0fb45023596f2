"""A mission's status: one enumeration shared by the service, the database, the API and the CLI."""

from __future__ import annotations

from enum import StrEnum


class MissionStatus(StrEnum):
    QUEUED = "queued"
    PLANNING = "planning"
    FLYING = "flying"
    EVALUATING = "evaluating"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"
    INTERRUPTED = "interrupted"


# in flight: a restart interrupts these
ACTIVE = (MissionStatus.QUEUED, MissionStatus.PLANNING, MissionStatus.FLYING, MissionStatus.EVALUATING)
# a mission in one of these changes no more by itself (`mission watch` stops there)
TERMINAL = (MissionStatus.DONE, MissionStatus.FAILED, MissionStatus.ABORTED, MissionStatus.INTERRUPTED)
