# The uav-cluster stack in three containers: PostgreSQL (`db`), the REST API + GCS (`service`) and the
# simulated fleet (`sim`). From the repository root:
#   docker compose -f docker/compose.yaml up --build -d        (Compose v2)
#   docker-compose -f docker/compose.yaml up --build -d        (Compose 1.29, Debian's docker-compose)
# API on http://127.0.0.1:8000 (this host only); the database in the named volume `uavcluster-pgdata`.
# Written for both Compose v2 and 1.29.2: no top-level `name:` (the project name comes from
# COMPOSE_PROJECT_NAME in docker/.env) and no `restart:` under depends_on (1.29 rejects both).
# Where no registry is reachable: BASE_IMAGE=local/debian-python:bookworm and
# POSTGRES_IMAGE=local/postgres:15 (docker/build-local-base.sh makes both; see docker/README.md).

services:
  db:
    image: ${POSTGRES_IMAGE:-postgres:15}
    environment:
      POSTGRES_USER: uav
      # The server is reachable only on the stack's own network (no port is published). The password
      # is set when the volume is first initialised; changing it later needs ALTER ROLE as well.
      POSTGRES_PASSWORD: ${UAVCLUSTER_DB_PASSWORD:-uavcluster}
      POSTGRES_DB: uavcluster
    volumes:
      - uavcluster-pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "uav", "-d", "uavcluster", "-h", "127.0.0.1"]
      interval: 5s
      timeout: 5s
      start_period: 30s
      retries: 5
    restart: unless-stopped

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    image: uav-cluster:latest
    environment:
      # `serve` and `officer` both read the database URL from here.
      UAVCLUSTER_DB: postgresql+psycopg://uav:${UAVCLUSTER_DB_PASSWORD:-uavcluster}@db:5432/uavcluster
    command: ["serve", "--host", "0.0.0.0", "--port", "8000",
              "--connect", "udpin://0.0.0.0:14550", "--map", "world:demo"]
    ports:
      - "127.0.0.1:${UAVCLUSTER_API_PORT:-8000}:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      # Neither base image has curl; Python is there anyway.
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3).status != 200)"]
      interval: 5s
      timeout: 5s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  sim:
    image: uav-cluster:latest  # built by `service`; never looked for on a registry
    pull_policy: never
    depends_on:
      service:
        condition: service_healthy
    # The emulator sends to --gcs-host as given, datagram by datagram: a host name would mean a DNS
    # lookup per packet, and once the service answers from its IP every vehicle would send twice.
    # So the name is resolved once, here, to the service's address (a re-created `service` may get
    # another one: restart `sim` after re-creating `service` alone). The vehicles bind 127.0.0.1
    # unless told: in its own container the fleet must bind 0.0.0.0 to reach the service and be answered.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        gcs=$$(getent ahostsv4 service | awk 'NR == 1 {print $$1}');
        [ -n "$$gcs" ] || { echo "sim: cannot resolve the host 'service'" >&2; exit 1; };
        exec uavcluster sim --vehicles 5 --world demo --gcs-host "$$gcs" --gcs-port 14550 --bind-host 0.0.0.0
        --param BAT1_CAPACITY=10000
    restart: unless-stopped

volumes:
  uavcluster-pgdata:
