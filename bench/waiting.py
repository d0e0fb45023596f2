"""Waiting for another process by polling with a deadline (never a bare sleep)."""

from __future__ import annotations

import time


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05, what: str = "condition"):
    """predicate's first truthy value, polled every interval_s; TimeoutError after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
