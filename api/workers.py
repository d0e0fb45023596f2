"""Worker processes for the service's CPU-heavy pure work: mission planning and result evaluation.

Either on the event loop would stall the GCS and every request with it (a large plan took
7.8 s of /healthz). Each job kind gets its own process, so a plan never waits behind a map being
rendered; a process is spawned (not forked: the parent holds sockets and an event loop) on first
use or at warm-up.
"""

from __future__ import annotations

import asyncio
import dataclasses
import multiprocessing
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from mission.planner import FleetView


class WorkerLost(RuntimeError):
    """The worker process died (killed, out of memory) during a job; the next job starts a new one."""


class Worker:
    def __init__(self, name: str) -> None:
        self.name = name
        self._pool: ProcessPoolExecutor | None = None

    async def run(self, fn, *args):
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        try:
            return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)
        except BrokenProcessPool as exc:  # a broken pool refuses every later job: start afresh next time
            self.shutdown()
            raise WorkerLost(f"the {self.name} worker stopped during the job; try again") from exc

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def portable_view(view: FleetView) -> FleetView:
    """The fleet view without what the planner never reads: a vehicle's payload buffer holds up to
    100,000 readings, which would be pickled to the worker with every plan."""
    slim = {s: dataclasses.replace(v, payload=deque(maxlen=1), statustext=deque(maxlen=1))
            for s, v in view.vehicles.items()}
    return FleetView(slim, dict(view.busy), view.now_s)


def warm_up_planner() -> bool:
    import mission.planner  # noqa: F401 - the import is the point

    return True
