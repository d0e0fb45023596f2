"""Schemathesis against the API: generated requests, each answer checked against the OpenAPI
document. One engine for the test (tests/test_api_fuzz.py) and `bench faults`' api_fuzz section.

The app runs in-process (ASGI) with a real SQLite file, its GCS on a free UDP port and no vehicles;
a fleet origin is set so mission requests reach the planner's checks. Seeded: the same cases every
run. Positive and negative generation both run. Which checks, and why:
- not_a_server_error, status_code_conformance, response_schema_conformance,
  content_type_conformance: what the API promises about every answer;
- negative_data_rejection: a request that violates the schema (wrong type, out of range, extra
  field, missing token header) must get a 4xx, never a 2xx;
- positive_data_acceptance (2xx, 401, 403, 404, 409): a schema-valid request may be refused for the
  state of the world (no such mission, a mission not done), never as malformed; not for
  POST /missions, whose GeoJSON and fleet checks no JSON schema can express (a schema-valid polygon
  can intersect itself, and this service has no vehicles), so 422 is its documented answer there.
"""

from __future__ import annotations

import contextlib
import socket
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

ORIGIN = (30.2741, 120.1551, 10.0)
NO_ACCEPTANCE_CHECK = {"POST /api/v1/missions"}
# schemathesis failure classes by what they mean here
SERVER_ERRORS = {"ServerError"}
SCHEMA_VIOLATIONS = {"JsonSchemaError", "UndefinedStatusCode", "UndefinedContentType", "MissingContentType",
                     "MalformedMediaType", "MalformedJson", "ContentDeserializationError", "DiscriminatorMismatch",
                     "MissingHeaders", "UnsupportedMethodResponse", "AllowHeaderMismatch"}


@dataclass
class FuzzReport:
    cases: int = 0
    seed: int = 0
    examples_per_operation: int = 0
    failures: dict[tuple[str, str, str], str] = field(default_factory=dict)  # (operation, mode, kind) -> example
    counts: Counter = field(default_factory=Counter)  # failure class -> failed cases

    @property
    def server_errors(self) -> int:
        return sum(n for k, n in self.counts.items() if k in SERVER_ERRORS)

    @property
    def schema_violations(self) -> int:
        return sum(n for k, n in self.counts.items() if k in SCHEMA_VIOLATIONS)

    def summary(self) -> dict:
        return {"cases": self.cases, "seed": self.seed, "examples_per_operation_and_mode": self.examples_per_operation,
                "server_errors": self.server_errors, "schema_violations": self.schema_violations,
                "failures_by_kind": dict(self.counts)}


def _checks(label: str) -> list:
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        negative_data_rejection,
        positive_data_acceptance,
        response_schema_conformance,
        status_code_conformance,
    )

    checks = [not_a_server_error, status_code_conformance, response_schema_conformance, content_type_conformance,
              negative_data_rejection]
    return checks + ([] if label in NO_ACCEPTANCE_CHECK else [positive_data_acceptance])


def _negates_headers(case) -> bool:
    """The case is about a missing or wrong Authorization header: send it as generated."""
    meta = case.meta
    return meta is not None and any(loc.name == "HEADER" and info.mode.is_negative
                                    for loc, info in meta.components.items())


def _fuzz_operation(operation, mode, token: str, examples: int, seed: int, report: FuzzReport) -> None:
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as fixed_seed
    from hypothesis.errors import Unsatisfiable

    checks = _checks(operation.label)

    @fixed_seed(seed)
    @settings(max_examples=examples, derandomize=False, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case) -> None:
        report.cases += 1
        headers = None if _negates_headers(case) else {"Authorization": f"Bearer {token}"}
        try:
            case.call_and_validate(headers=headers, checks=checks)
        except BaseExceptionGroup as group:  # schemathesis's FailureGroup: one per failed check
            for failure in group.exceptions:
                _record(report, operation.label, mode.value, type(failure).__name__,
                        getattr(failure, "title", ""), f"{failure}", case)
        except Exception as exc:  # in-process, an exception the app did not handle arrives here: a 500
            _record(report, operation.label, mode.value, "ServerError", f"unhandled {type(exc).__name__}",
                    repr(exc), case)

    with contextlib.suppress(Unsatisfiable):  # nothing to negate (an operation without parameters)
        run()


def _record(report: FuzzReport, label: str, mode: str, kind: str, title: str, text: str, case) -> None:
    report.counts[kind] += 1
    report.failures.setdefault((label, mode, title or kind), f"{text}\n  request: {case.as_curl_command()}")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fuzz_service(workdir: Path, examples_per_operation: int = 40, seed: int = 1) -> FuzzReport:
    """Start the app in-process, fuzz every operation in both generation modes, stop it."""
    import schemathesis
    from schemathesis import GenerationMode
    from schemathesis.python import asgi

    from api.app import create_app
    from api.auth import add_officer
    from api.db import make_engine, session_factory
    from api.service import ServiceSettings

    workdir.mkdir(parents=True, exist_ok=True)
    db_url = f"sqlite:///{workdir / 'fuzz.db'}"
    engine = make_engine(db_url)
    with session_factory(engine)() as s:
        token = add_officer(s, "fuzzer", "commander")
    engine.dispose()
    app = create_app(ServiceSettings(db_url=db_url, gcs_urls=[f"udpin://127.0.0.1:{_free_udp_port()}"],
                                     origin=ORIGIN))
    report = FuzzReport(seed=seed, examples_per_operation=examples_per_operation)
    try:
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)  # starts the app's lifespan
        for result in schema.get_all_operations():
            operation = result.ok()
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                _fuzz_operation(operation, mode, token, examples_per_operation, seed, report)
    finally:
        asgi.shutdown_lifespans()  # stops the service: its GCS socket, its worker processes
    return report


def api_fuzz(workdir: Path, examples_per_operation: int = 40, seed: int = 1) -> dict:
    """`bench faults`' api_fuzz section."""
    return fuzz_service(workdir, examples_per_operation, seed).summary()
