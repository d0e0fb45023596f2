"""Schemathesis against the real app (bench/api_fuzz.py: in-process ASGI, a real SQLite file, the
GCS on a free UDP port, no vehicles): no generated request may get a server error, and every answer
must match the OpenAPI document (status code, body schema, media type). Seed 1, so the same cases
every run; which checks run and why is in bench/api_fuzz.py."""

from __future__ import annotations

import os

import pytest

pytest.importorskip("schemathesis")

from api.app import create_app  # noqa: E402
from api.service import ServiceSettings  # noqa: E402
from bench.api_fuzz import fuzz_service  # noqa: E402

EXAMPLES_PER_OPERATION = int(os.environ.get("UAVC_FUZZ_EXAMPLES", "40"))  # per generation mode


def test_fuzzed_requests_get_documented_answers_and_no_server_errors(tmp_path) -> None:
    report = fuzz_service(tmp_path / "fuzz", EXAMPLES_PER_OPERATION, seed=1)
    text = "\n\n".join(f"{op} [{mode}] {title}:\n{example[:1500]}"
                        for (op, mode, title), example in report.failures.items())
    assert not report.failures, f"{len(report.failures)} kinds of failure in {report.cases} cases:\n{text}"
    assert report.server_errors == report.schema_violations == 0
    assert report.cases >= 10 * EXAMPLES_PER_OPERATION, f"only {report.cases} cases ran"
    print(report.summary())


def test_an_undeclared_method_gets_405_with_every_declared_method_in_allow(tmp_path) -> None:
    """The router alone names only the first matching route's methods (PUT /api/v1/missions said
    `Allow: POST` though GET is served too)."""
    import asyncio
    import re

    import httpx

    app = create_app(ServiceSettings(db_url=f"sqlite:///{tmp_path / 'allow.db'}"))
    paths = app.openapi()["paths"]

    async def probe() -> dict[str, tuple[int, set[str], set[str]]]:
        out = {}
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            for template, operations in paths.items():
                declared = {m.upper() for m in operations}
                method = next(m for m in ("PUT", "DELETE", "PATCH", "POST") if m not in declared)
                r = await client.request(method, re.sub(r"\{[^/]+?\}", "1", template))
                allow = {m.strip() for m in r.headers.get("allow", "").split(",") if m.strip()}
                out[f"{method} {template}"] = (r.status_code, allow, declared)
        return out

    answers = asyncio.run(probe())
    assert len(answers) == len(paths) >= 15
    wrong = {k: v for k, v in answers.items() if v[0] != 405 or v[1] != v[2]}
    assert not wrong, wrong
