"""The service's worker processes: jobs run in another process, and a worker killed mid-job fails
that job with WorkerLost (a 503, not a 500) while the next job gets a fresh process."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from api.workers import Worker, WorkerLost


def _pid() -> int:
    return os.getpid()


def test_a_killed_worker_fails_its_job_and_the_next_job_gets_a_new_one():
    async def scenario() -> None:
        worker = Worker("test")
        try:
            first = await worker.run(_pid)
            assert first != os.getpid()
            job = asyncio.ensure_future(worker.run(time.sleep, 30.0))
            await asyncio.sleep(0.2)
            os.kill(first, signal.SIGKILL)
            with pytest.raises(WorkerLost, match="the test worker stopped"):
                await job
            second = await worker.run(_pid)
            assert second not in (first, os.getpid())
        finally:
            worker.shutdown()

    asyncio.run(scenario())
