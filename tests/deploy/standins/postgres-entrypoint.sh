#!/bin/sh
# The stand-in postgres image's entry point (see build.sh): the parts of the official image's
# that docker/compose.yaml relies on. Initialises $PGDATA once, as POSTGRES_USER with the
# password of POSTGRES_PASSWORD_FILE and a database POSTGRES_DB, then runs the server as postgres.
set -eu
USER_NAME=${POSTGRES_USER:-postgres}
DB=${POSTGRES_DB:-$USER_NAME}
if [ "$(id -u)" = 0 ]; then
  chown -R postgres:postgres "$PGDATA" /var/run/postgresql
  [ -n "${POSTGRES_PASSWORD_FILE:-}" ] && cp "$POSTGRES_PASSWORD_FILE" /tmp/pgpass && chown postgres /tmp/pgpass
  exec setpriv --reuid=postgres --regid=postgres --init-groups "$0" "$@"
fi
if [ ! -s "$PGDATA/PG_VERSION" ]; then
  PW=/tmp/pgpass
  [ -s "$PW" ] || { echo "POSTGRES_PASSWORD_FILE is required" >&2; exit 1; }
  initdb -D "$PGDATA" -U "$USER_NAME" --pwfile="$PW" --auth-local=trust --auth-host=scram-sha-256 >/dev/null
  echo "listen_addresses = '*'" >> "$PGDATA/postgresql.conf"
  echo "host all all all scram-sha-256" >> "$PGDATA/pg_hba.conf"
  pg_ctl -D "$PGDATA" -o "-c listen_addresses=''" -w start >/dev/null
  [ "$DB" = postgres ] || createdb -U "$USER_NAME" "$DB"
  pg_ctl -D "$PGDATA" -m fast -w stop >/dev/null
fi
rm -f /tmp/pgpass
exec "$@"
