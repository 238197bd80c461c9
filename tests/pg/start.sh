#!/bin/bash
# Starts a throwaway PostgreSQL 15 with PostGIS for the tests: a cluster in DIR ($1) made by
# initdb, listening only on a unix socket in DIR (port number $2 names the socket), with a
# database `landing` that has the postgis extension. Prints nothing on success; the server's
# pid is DIR/data/postmaster.pid's first line. Stop it with `pg_ctl -D DIR/data stop -m fast`
# (or by that pid). PostgreSQL refuses to run as root: as root, the cluster belongs to the
# `postgres` user that Debian's package creates.
set -euo pipefail
D=$(realpath -m "$1"); PORT=$2
BIN=/usr/lib/postgresql/15/bin
[ -x "$BIN/initdb" ] || { echo "PostgreSQL 15 is not installed (scripts/deps.sh installs it)" >&2; exit 1; }
mkdir -p "$D"
as=()
if [ "$(id -u)" -eq 0 ]; then
  chown postgres: "$D"
  as=(runuser -u postgres --)
fi
"${as[@]}" "$BIN/initdb" -D "$D/data" -A trust -U postgres -E UTF8 --no-locale >"$D/initdb.log" 2>&1
"${as[@]}" "$BIN/pg_ctl" -D "$D/data" -l "$D/server.log" -w -t 60 \
    -o "-k $D -p $PORT -c listen_addresses='' -c fsync=off -c max_connections=40" start >/dev/null
"${as[@]}" "$BIN/psql" -h "$D" -p "$PORT" -U postgres -q -v ON_ERROR_STOP=1 \
    -c "CREATE DATABASE landing" -d postgres >/dev/null
"${as[@]}" "$BIN/psql" -h "$D" -p "$PORT" -U postgres -q -v ON_ERROR_STOP=1 \
    -c "CREATE EXTENSION postgis" -d landing >/dev/null
