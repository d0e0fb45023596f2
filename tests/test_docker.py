"""The Docker image and the compose stack, built and run for real (`make test-docker`).

For each Compose found (v2 as `docker compose`, and Debian's docker-compose 1.29): build the image
from docker/Dockerfile, start db + service + sim from docker/compose.yaml under a project name and an
API port of its own, wait until /healthz reports the five vehicles ready, create a commander with
`run --rm service officer add`, fly examples/dust_before.json to `done` through the API, and read the
mission back from the PostgreSQL container. The stack and its volume are removed afterwards.

An image build takes minutes, more than the suite's budget, so this runs only when asked
(UAVCLUSTER_TEST_DOCKER=1, which `make test-docker` sets) and a Docker daemon answers; otherwise
it skips and says which is missing. Base images: BASE_IMAGE and POSTGRES_IMAGE, as the compose file
reads them; unset, the local ones docker/build-local-base.sh makes from Debian packages (built
here first if the daemon lacks them), since no image registry may be reachable.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import httpx
import pytest

from .sitl import wait_until

pytestmark = [pytest.mark.docker, pytest.mark.timeout(2400)]

REPO = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO / "docker" / "compose.yaml"
BASE_SCRIPT = REPO / "docker" / "build-local-base.sh"
LOCAL_IMAGES = {"BASE_IMAGE": ("local/debian-python:bookworm", "python"),
                "POSTGRES_IMAGE": ("local/postgres:15", "postgres")}
FLEET = 5  # the compose file's `sim --vehicles 5`
# Which Compose, how it is called, and the version line it must print.
COMPOSES = {"v2": (["docker", "compose"], "2."), "1.29": (["docker-compose"], "1.29.")}


def _run(argv: list[str], timeout_s: float, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=REPO)
    if check and done.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} exited {done.returncode}:\n"
                             f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


def _docker_missing() -> str | None:
    """Why no Docker daemon can be used, or None when one answers."""
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], 30, check=False)
    except subprocess.TimeoutExpired:
        return "no Docker daemon reachable (docker info timed out)"
    if info.returncode != 0 or not info.stdout.strip():
        return f"no Docker daemon reachable (docker info: {(info.stderr.strip() or info.stdout.strip())[:200]})"
    return None


def _image_present(name: str) -> bool:
    return _run(["docker", "image", "inspect", name], 30, check=False).returncode == 0


@pytest.fixture(scope="module")
def base_images() -> dict[str, str]:
    missing = _docker_missing()
    if missing:
        pytest.skip(f"{missing}: the Docker image and compose stack were not built or run")
    if os.environ.get("UAVCLUSTER_TEST_DOCKER") != "1":
        pytest.skip("the Docker build-and-run test takes minutes: set UAVCLUSTER_TEST_DOCKER=1 (make test-docker)")
    images = {}
    for var, (local, part) in LOCAL_IMAGES.items():
        images[var] = os.environ.get(var) or local
        if images[var] == local and not _image_present(local):
            if shutil.which("mmdebstrap") is None:
                pytest.skip(f"{local} is missing and mmdebstrap is not installed to build it "
                            f"(apt-get install -y mmdebstrap), nor is {var} set")
            _run(["sh", str(BASE_SCRIPT), part], 1500)
    return images


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("compose", sorted(COMPOSES))
def test_compose_stack_builds_starts_and_flies_a_mission(compose, base_images):
    argv, version_prefix = COMPOSES[compose]
    if shutil.which(argv[0]) is None:
        pytest.skip(f"{argv[0]} is not installed")
    version = _run([*argv, "version", "--short"], 60, check=False)
    if version.returncode != 0 or not version.stdout.strip().lstrip("v").startswith(version_prefix):
        pytest.skip(f"Compose {compose} not found: `{' '.join(argv)} version --short` answered "
                    f"{(version.stdout.strip() or version.stderr.strip())[:120]!r}")

    project = f"uavc-test-{uuid.uuid4().hex[:8]}"
    port = _free_tcp_port()
    env = {**os.environ, **base_images, "UAVCLUSTER_API_PORT": str(port)}
    compose_cmd = [*argv, "-f", str(COMPOSE_FILE), "-p", project]
    try:
        _run([*compose_cmd, "up", "--build", "-d"], 1500, env)

        base = f"http://127.0.0.1:{port}"

        def fleet_ready():
            try:
                health = httpx.get(f"{base}/healthz", timeout=5).json()
            except (httpx.HTTPError, ValueError):
                return None
            return health if health.get("vehicles_ready") == FLEET else None

        health = wait_until(fleet_ready, 300, 1.0, f"/healthz reporting {FLEET} vehicles ready")
        assert health["status"] == "ok" and health["vehicles"] == FLEET

        officer = _run([*compose_cmd, "run", "--rm", "-T", "service", "officer", "add", "tester",
                        "--role", "commander"], 300, env)
        token = officer.stdout.strip().splitlines()[-1].strip()
        client = httpx.Client(base_url=f"{base}/api/v1", headers={"Authorization": f"Bearer {token}"}, timeout=30)
        assert client.get("/vehicles").status_code == 200

        spec = json.loads((REPO / "examples" / "dust_before.json").read_text())
        created = client.post("/missions", json=spec)
        assert created.status_code == 201, created.text
        mission_id = created.json()["id"]
        seen: list[tuple[str, float]] = []

        def finished():
            m = client.get(f"/missions/{mission_id}").json()
            seen.append((m["status"], m["progress"]))
            return m if m["status"] in ("done", "failed", "aborted") else None

        started = time.monotonic()
        try:
            mission = wait_until(finished, 900, 2.0, f"mission {mission_id} to finish")
        except TimeoutError as exc:
            raise AssertionError(f"{exc}; last states {seen[-5:]}") from exc
        print(f"compose {compose}: /healthz {health}; mission {mission_id} {mission['status']} "
              f"after {time.monotonic() - started:.0f} s, {mission['samples']} samples")
        assert mission["status"] == "done", mission["message"]
        assert mission["progress"] == pytest.approx(1.0)
        assert mission["samples"] > 0
        result = client.get(f"/missions/{mission_id}/result")
        assert result.status_code == 200, result.text

        # The service's database is the PostgreSQL container's, not a file in the service's own.
        row = _run([*compose_cmd, "exec", "-T", "db", "psql", "-U", "uav", "-d", "uavcluster", "-tAc",
                    f"SELECT status, sample_count FROM missions WHERE id = {int(mission_id)}"], 120, env)
        assert row.stdout.strip() == f"done|{mission['samples']}"
    except BaseException:
        logs = _run([*compose_cmd, "logs", "--no-color", "--tail", "40"], 120, env, check=False)
        print(logs.stdout[-8000:], logs.stderr[-2000:])
        raise
    finally:
        _run([*compose_cmd, "down", "-v", "--remove-orphans"], 300, env, check=False)
