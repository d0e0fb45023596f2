# uav-cluster: one image for both halves of the stack (`uavcluster sim` and `uavcluster serve`).
# Build from the repository root:  docker build -f docker/Dockerfile -t uav-cluster .
# The base image is a build argument, so an image can be built where no registry is reachable: any
# image with CPython 3.11 and `python`/`pip` on PATH works, e.g. the one docker/build-local-base.sh
# makes from Debian packages:  docker build --build-arg BASE_IMAGE=local/debian-python:bookworm ...
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # pymavlink reads this at import: without it MAVLink 2 fields are lost.
    MAVLINK20=1 \
    # numba's cache of the emulator's flight kernel and the MPC's QP solver: compiled once here, at build time, and found
    # by the unprivileged user at run time (beside the installed source it would be root's only).
    NUMBA_CACHE_DIR=/opt/numba-cache \
    UAVCLUSTER_DB=sqlite:////data/uavcluster.db

# Every dependency ships manylinux wheels for CPython 3.11, so no compiler is needed. The postgres
# extra (psycopg) is in: the compose file's database is PostgreSQL.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY autopilot_sim ./autopilot_sim
COPY gcs ./gcs
COPY mission ./mission
COPY api ./api
COPY bench ./bench
RUN pip install '.[postgres]' && cd / && rm -rf /src \
    && python -c "from autopilot_sim.compiled_plant import warm_up; print(f'flight kernel ready ({warm_up():.1f} s)')" \
    && python -c "from gcs.control.mpc_ipm import warm_up; print(f'MPC QP solver ready ({warm_up():.1f} s)')"

# Not root: the service only needs its database directory (and the kernel cache, should numba
# have to recompile for another CPU).
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin uav \
    && mkdir /data && chown uav:uav /data && chown -R uav:uav /opt/numba-cache
USER uav
# /data holds the SQLite database of a plain `docker run` (mount a volume there: -v NAME:/data). No
# VOLUME line: under compose the database is PostgreSQL's and each `up` would leave an unused
# anonymous volume behind.
WORKDIR /data

# 8000: REST API. 14550/udp: the GCS link the vehicles send to.
EXPOSE 8000 14550/udp
ENTRYPOINT ["uavcluster"]
CMD ["--help"]
