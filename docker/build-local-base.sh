#!/bin/sh
# Builds the two base images the compose stack needs from Debian packages alone, for a host that
# reaches Debian's package mirror but no image registry (mmdebstrap bookworm, then `docker import`):
#
#   local/debian-python:bookworm   CPython 3.11 from Debian with a venv in /opt/python on PATH
#                                  (`python`, `pip`, as in python:3.11-slim): docker/Dockerfile's
#                                  BASE_IMAGE.
#   local/postgres:15              Debian's postgresql (15) with docker/postgres-entrypoint.sh: the
#                                  official postgres image's interface (POSTGRES_USER, POSTGRES_PASSWORD,
#                                  POSTGRES_DB, PGDATA=/var/lib/postgresql/data, port 5432,
#                                  pg_isready on PATH): compose's POSTGRES_IMAGE.
#
# Usage (as root, from anywhere):  sh docker/build-local-base.sh [python|postgres|all]   (default all)
# Needs: mmdebstrap and a running dockerd.  MIRROR overrides the Debian mirror
# (default http://deb.debian.org/debian).
#
# Certificates: the host's own CAs in /usr/local/share/ca-certificates (a TLS-inspecting proxy's,
# say) are copied into the python base, so that pip inside `docker build` trusts what pip on the
# host trusts. They are only in the local image, never in this repository.
set -eu

what=${1:-all}
case "$what" in python|postgres|all) ;; *) echo "usage: $0 [python|postgres|all]" >&2; exit 2 ;; esac
here=$(cd "$(dirname "$0")" && pwd)
mirror=${MIRROR:-http://deb.debian.org/debian}
suite=bookworm
PYTHON_IMAGE=${PYTHON_IMAGE:-local/debian-python:bookworm}
POSTGRES_IMAGE=${POSTGRES_IMAGE:-local/postgres:15}
PG_MAJOR=15

command -v mmdebstrap >/dev/null || { echo "$0: mmdebstrap is missing (apt-get install -y mmdebstrap)" >&2; exit 1; }
docker info >/dev/null 2>&1 || { echo "$0: no Docker daemon answers (start dockerd, see docker/README.md)" >&2; exit 1; }

work=$(mktemp -d /tmp/uavc-base.XXXXXX)
trap 'rm -rf "$work"' EXIT
trap 'exit 130' INT TERM

# Documentation, man pages and translations are not needed in a container.
slim="--dpkgopt=path-exclude=/usr/share/man/* --dpkgopt=path-exclude=/usr/share/doc/*
 --dpkgopt=path-include=/usr/share/doc/*/copyright --dpkgopt=path-exclude=/usr/share/locale/*
 --dpkgopt=path-exclude=/usr/share/info/*"
# Leave no package lists or downloaded .debs in the image.
clean_hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*.bin "$1"/var/cache/apt/archives/*.deb'

build_python() {
    echo "== $PYTHON_IMAGE: mmdebstrap $suite with python3, python3-venv, ca-certificates, passwd (useradd)"
    cas=""
    if ls /usr/local/share/ca-certificates/*.crt >/dev/null 2>&1; then cas=/usr/local/share/ca-certificates; fi
    # shellcheck disable=SC2086  # $slim is a list of options
    mmdebstrap --variant=minbase --include=python3,python3-venv,ca-certificates,passwd $slim \
        ${cas:+--customize-hook="copy-in $cas /usr/local/share"} \
        --customize-hook='chroot "$1" update-ca-certificates >/dev/null' \
        --customize-hook='chroot "$1" python3 -m venv /opt/python' \
        --customize-hook="$clean_hook" \
        "$suite" "$work/python.tar" "$mirror"
    # PIP_CERT: pip in a venv trusts its own bundled certifi, not the system's store; point it at the
    # system store (which holds the CAs copied above).
    docker import \
        --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' \
        --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
        --change 'CMD ["python"]' \
        "$work/python.tar" "$PYTHON_IMAGE" >/dev/null
    rm -f "$work/python.tar"
    docker run --rm "$PYTHON_IMAGE" python -c 'import sys; print("python", sys.version.split()[0])'
}

build_postgres() {
    echo "== $POSTGRES_IMAGE: mmdebstrap $suite with postgresql ($PG_MAJOR), util-linux (runuser)"
    # No cluster at install time: the entrypoint makes one in PGDATA (the volume) on first start.
    # shellcheck disable=SC2086
    mmdebstrap --variant=minbase --include=postgresql,util-linux $slim \
        --essential-hook='mkdir -p "$1"/etc/postgresql-common && echo "create_main_cluster = false" > "$1"/etc/postgresql-common/createcluster.conf' \
        --customize-hook="copy-in $here/postgres-entrypoint.sh /usr/local/bin" \
        --customize-hook='chmod 0755 "$1"/usr/local/bin/postgres-entrypoint.sh' \
        --customize-hook="$clean_hook" \
        "$suite" "$work/postgres.tar" "$mirror"
    docker import \
        --change "ENV PATH=/usr/lib/postgresql/$PG_MAJOR/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin" \
        --change 'ENV LANG=C.UTF-8' \
        --change 'ENV PGDATA=/var/lib/postgresql/data' \
        --change 'VOLUME ["/var/lib/postgresql/data"]' \
        --change 'EXPOSE 5432' \
        --change 'ENTRYPOINT ["/usr/local/bin/postgres-entrypoint.sh"]' \
        --change 'CMD ["postgres"]' \
        "$work/postgres.tar" "$POSTGRES_IMAGE" >/dev/null
    rm -f "$work/postgres.tar"
    docker run --rm --entrypoint postgres "$POSTGRES_IMAGE" --version
}

case "$what" in
    python) build_python ;;
    postgres) build_postgres ;;
    all) build_python; build_postgres ;;
esac
docker image ls --format '{{.Repository}}:{{.Tag}}  {{.Size}}' | grep -E "^($PYTHON_IMAGE|$POSTGRES_IMAGE) " || true
