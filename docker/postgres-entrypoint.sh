#!/bin/sh
# Entrypoint of local/postgres:15 (docker/build-local-base.sh): Debian's PostgreSQL server with the
# part of the official postgres image's interface that docker/compose.yaml uses, so either image
# can be the compose file's POSTGRES_IMAGE:
#   POSTGRES_PASSWORD (required), POSTGRES_USER (default postgres), POSTGRES_DB (default the user),
#   PGDATA (default /var/lib/postgresql/data), port 5432 on every interface, password (SCRAM) login
#   over TCP, trust only on the container's own Unix socket.
# On the first start (an empty PGDATA) it runs initdb and creates the database; later starts reuse it.
set -eu

PGDATA=${PGDATA:-/var/lib/postgresql/data}
POSTGRES_USER=${POSTGRES_USER:-postgres}
POSTGRES_DB=${POSTGRES_DB:-$POSTGRES_USER}
export PGDATA

if [ "${1:-postgres}" != postgres ]; then
    exec "$@"  # e.g. `docker run ... local/postgres:15 psql --version`
fi
shift || true

as_postgres() {
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

if [ "$(id -u)" = 0 ]; then
    mkdir -p "$PGDATA" /run/postgresql
    chown postgres:postgres "$PGDATA" /run/postgresql
    chmod 0700 "$PGDATA"
fi

if [ ! -s "$PGDATA/PG_VERSION" ]; then
    if [ -z "${POSTGRES_PASSWORD:-}" ]; then
        echo "postgres-entrypoint: POSTGRES_PASSWORD is not set; refusing to create a database without a password" >&2
        exit 1
    fi
    pwfile=$(mktemp)
    printf '%s\n' "$POSTGRES_PASSWORD" > "$pwfile"
    [ "$(id -u)" = 0 ] && chown postgres "$pwfile"
    as_postgres initdb --username="$POSTGRES_USER" --pwfile="$pwfile" --auth-local=trust \
        --auth-host=scram-sha-256 --encoding=UTF8 --locale=C.UTF-8 >/dev/null
    rm -f "$pwfile"
    # Other containers reach the server over the compose network: password login from any address.
    echo "host all all all scram-sha-256" >> "$PGDATA/pg_hba.conf"
    if [ "$POSTGRES_DB" != postgres ]; then
        # A server on the Unix socket only, long enough to create the database.
        as_postgres pg_ctl -D "$PGDATA" -w -o "-c listen_addresses=''" start >/dev/null
        as_postgres psql -v ON_ERROR_STOP=1 --username="$POSTGRES_USER" --dbname=postgres -q \
            -c "CREATE DATABASE \"$POSTGRES_DB\" OWNER \"$POSTGRES_USER\""
        as_postgres pg_ctl -D "$PGDATA" -w -m fast stop >/dev/null
    fi
    echo "postgres-entrypoint: created database $POSTGRES_DB (owner $POSTGRES_USER) in $PGDATA"
fi

if [ "$(id -u)" = 0 ]; then
    exec runuser -u postgres -- postgres -c listen_addresses='*' "$@"
fi
exec postgres -c listen_addresses='*' "$@"
