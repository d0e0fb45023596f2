"""Errors of the mission layer.

A `MissionValidationError` is also a `ValueError`: the API turns it into a 4xx whose message is
the exception text, so every message says exactly what is wrong and, where there is one, by how much.
"""

from __future__ import annotations


class MissionError(Exception):
    """Root of every mission-layer error."""


class MissionValidationError(MissionError, ValueError):
    """A mission request (geometry, limits, sampled data) that cannot be planned or evaluated."""
