#!/bin/sh
# First start on an empty volume: a cluster with POSTGRES_USER (password POSTGRES_PASSWORD, scram) owning
# POSTGRES_DB, reachable from the compose network; then (and on every later start) the server itself.
set -eu
: "${POSTGRES_USER:?}" "${POSTGRES_DB:?}"
if [ -z "${POSTGRES_PASSWORD:-}" ]; then
    echo "postgres: no password: set EXPRES_POSTGRES_PASSWORD for the fleet profile (docs/fleet.md)" >&2
    exit 1
fi
if [ ! -s "$PGDATA/PG_VERSION" ]; then
    pwfile="$(mktemp)"
    printf '%s\n' "$POSTGRES_PASSWORD" >"$pwfile"
    # Local socket (inside the container only): trust; over the network: the password.
    initdb -D "$PGDATA" -U "$POSTGRES_USER" --pwfile="$pwfile" --auth-local=trust --auth-host=scram-sha-256 -E UTF8
    rm -f "$pwfile"
    echo "host all all 0.0.0.0/0 scram-sha-256" >>"$PGDATA/pg_hba.conf"
    pg_ctl -D "$PGDATA" -o "-c listen_addresses=''" -w start
    createdb -U "$POSTGRES_USER" -O "$POSTGRES_USER" "$POSTGRES_DB"
    pg_ctl -D "$PGDATA" -m fast -w stop
fi
exec postgres -D "$PGDATA" -c listen_addresses='*'
