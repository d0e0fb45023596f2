# uav-cluster: one image for both halves of the stack (`uavcluster sim` and `uavcluster serve`).
# Build from the repository root:  docker build -f docker/Dockerfile -t uav-cluster .
# The base image is a build argument, so an image can be built where no registry is reachable: any
# image with CPython 3.11 and pip works (e.g. one made from Debian packages with debootstrap and
# `docker import`):  docker build --build-arg BASE_IMAGE=local/debian-python:bookworm ...
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # pymavlink reads this at import: without it MAVLink 2 fields are lost.
    MAVLINK20=1 \
    UAVCLUSTER_DB=sqlite:////data/uavcluster.db

# Every dependency ships manylinux wheels for CPython 3.11, so no compiler is needed.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY autopilot_sim ./autopilot_sim
COPY gcs ./gcs
COPY mission ./mission
COPY api ./api
COPY bench ./bench
RUN pip install . && rm -rf /src

# Not root: the service only needs its database directory.
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin uav \
    && mkdir /data && chown uav:uav /data
USER uav
WORKDIR /data
VOLUME ["/data"]

# 8000: REST API. 14550/udp: the GCS link the vehicles send to.
EXPOSE 8000 14550/udp
ENTRYPOINT ["uavcluster"]
CMD ["--help"]
