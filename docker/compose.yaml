# The uav-cluster stack in two containers: the simulated fleet (`sim`) and the REST API + GCS (`service`).
#   docker compose -f docker/compose.yaml up --build
# API on http://127.0.0.1:8000 (this host only); SQLite database in the named volume `uavcluster-data`.
name: uav-cluster

services:
  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: uav-cluster:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000",
              "--connect", "udpin://0.0.0.0:14550", "--db", "sqlite:////data/uavcluster.db", "--map", "world:demo"]
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - uavcluster-data:/data
    healthcheck:
      # The slim image has no curl; Python is there anyway.
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3).status != 200)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped

  sim:
    image: uav-cluster:latest  # built by `service`; never looked for on a registry
    pull_policy: never
    depends_on:
      service:
        condition: service_healthy
        restart: true  # a re-created service may have a new address: resolve it again
    # The emulator sends to --gcs-host as given, datagram by datagram: a host name would mean a DNS
    # lookup per packet, and once the service answers from its IP every vehicle would send twice.
    # So the name is resolved once, here, to the service's address. The vehicles bind 127.0.0.1 unless
    # told: in its own container the fleet must bind 0.0.0.0 to reach the service and be answered.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        gcs=$$(getent ahostsv4 service | awk 'NR == 1 {print $$1}');
        [ -n "$$gcs" ] || { echo "sim: cannot resolve the host 'service'" >&2; exit 1; };
        exec uavcluster sim --vehicles 5 --world demo --gcs-host "$$gcs" --gcs-port 14550 --bind-host 0.0.0.0
        --param BAT1_CAPACITY=10000
    restart: unless-stopped

volumes:
  uavcluster-data:
