"""Schemathesis against the real app (in-process ASGI, a real SQLite file, the GCS on a free UDP
port, no vehicles): no generated request may get a server error, and every answer must match the
OpenAPI document (status code, body schema, media type).

Seeded and derandomized: the same cases every run. Positive and negative generation both run.
Which checks, and why:
- not_a_server_error, status_code_conformance, response_schema_conformance,
  content_type_conformance: what the API promises about every answer.
- negative_data_rejection: a request that violates the schema (wrong type, out of range, extra
  field, missing token header) must get a 4xx, never a 2xx.
- positive_data_acceptance (2xx, 401, 403, 404, 409): a schema-valid request may be refused for
  the state of the world (no such mission, a mission not done), never as malformed; not for
  POST /missions, whose GeoJSON and fleet checks no JSON schema can express (a schema-valid
  polygon can intersect itself, and this service has no vehicles), so 422 is its documented answer.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_schema_conformance,
    status_code_conformance,
)

from api.app import create_app  # noqa: E402
from api.auth import add_officer  # noqa: E402
from api.db import make_engine, session_factory  # noqa: E402
from api.service import ServiceSettings  # noqa: E402

EXAMPLES_PER_OPERATION = int(os.environ.get("UAVC_FUZZ_EXAMPLES", "40"))  # per generation mode
ORIGIN = (30.2741, 120.1551, 10.0)  # a fleet frame, so mission requests reach the planner's checks
CHECKS = [not_a_server_error, status_code_conformance, response_schema_conformance, content_type_conformance,
          negative_data_rejection]
NO_ACCEPTANCE_CHECK = {"POST /api/v1/missions"}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def fuzz_target(tmp_path_factory):
    tmp: Path = tmp_path_factory.mktemp("fuzz")
    db_url = f"sqlite:///{tmp / 'fuzz.db'}"
    engine = make_engine(db_url)
    with session_factory(engine)() as s:
        token = add_officer(s, "fuzzer", "commander")
    engine.dispose()
    app = create_app(ServiceSettings(db_url=db_url, gcs_urls=[f"udpin://127.0.0.1:{_free_udp_port()}"],
                                     origin=ORIGIN))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)  # starts the app's lifespan
    try:
        yield schema, token
    finally:
        from schemathesis.python import asgi

        asgi.shutdown_lifespans()  # stops the service (its GCS socket, the evaluation worker)


def _negates_headers(case) -> bool:
    """The case is about a missing or wrong Authorization header: send it as generated."""
    meta = case.meta
    return meta is not None and any(loc.name == "HEADER" and info.mode.is_negative
                                    for loc, info in meta.components.items())


def _fuzz(operation, mode, checks, token: str, failures: dict) -> int:
    """Run one operation's generated cases in one generation mode; failures keyed by kind. Returns the
    number of cases sent."""
    sent = 0

    @settings(max_examples=EXAMPLES_PER_OPERATION, derandomize=True, database=None, deadline=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case) -> None:
        nonlocal sent
        sent += 1
        headers = None if _negates_headers(case) else {"Authorization": f"Bearer {token}"}
        try:
            case.call_and_validate(headers=headers, checks=checks)
        except BaseExceptionGroup as group:  # schemathesis's FailureGroup: one per failed check
            for failure in group.exceptions:
                key = (operation.label, mode.value, getattr(failure, "title", type(failure).__name__))
                failures.setdefault(key, f"{failure}\n  request: {case.as_curl_command()}")

    try:
        run()
    except Unsatisfiable:  # nothing to negate (an operation without parameters)
        assert mode is GenerationMode.NEGATIVE, operation.label
    return sent


def test_fuzzed_requests_get_documented_answers_and_no_server_errors(fuzz_target) -> None:
    schema, token = fuzz_target
    failures: dict[tuple[str, str, str], str] = {}
    sent = 0
    for result in schema.get_all_operations():
        operation = result.ok()
        checks = CHECKS + ([] if operation.label in NO_ACCEPTANCE_CHECK else [positive_data_acceptance])
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            sent += _fuzz(operation, mode, checks, token, failures)
    report = "\n\n".join(f"{op} [{mode}] {title}:\n{text[:1500]}" for (op, mode, title), text in failures.items())
    assert not failures, f"{len(failures)} kinds of failure in {sent} cases:\n{report}"
    assert sent >= 10 * EXAMPLES_PER_OPERATION, f"only {sent} cases ran"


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
