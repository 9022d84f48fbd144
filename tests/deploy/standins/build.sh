#!/bin/sh
# Stand-ins for the public base images docker/ names, built locally. They exist ONLY because this
# project's machines cannot reach Docker Hub; the real docker/Dockerfile and docker/compose.yaml
# keep the public images, and nothing here is shipped.
#
#   tests/deploy/standins/build.sh [WORKDIR]
#
# python:3.11-slim-bookworm  a debootstrapped Debian bookworm with Debian's python3.11 and venv
# postgres:16-bookworm       that base with Debian's PostgreSQL 15 and an entry point honouring
#                            POSTGRES_USER, POSTGRES_DB, POSTGRES_PASSWORD_FILE (and PGPORT)
# haproxy:2.8-bookworm       that base with Debian's HAProxy 2.6
#
# Each image is built only when missing. Needs root, debootstrap and a running Docker engine.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
WORK=${1:-/var/tmp/coexist-standins}
DOCKER=${DOCKER:-docker}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

have() { "$DOCKER" image inspect "$1" >/dev/null 2>&1; }

if ! have python:3.11-slim-bookworm; then
  ROOTFS="$WORK/rootfs"
  if [ ! -x "$ROOTFS/usr/bin/python3.11" ]; then
    rm -rf "$ROOTFS"
    mkdir -p "$WORK"
    debootstrap --variant=minbase --include=ca-certificates bookworm "$ROOTFS" "$MIRROR"
    # python3.11-venv in --include fails on a dependency debootstrap's resolver misses: apt it
    chroot "$ROOTFS" sh -c 'apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
        --no-install-recommends python3.11 python3.11-venv python3 python-is-python3 \
      && apt-get clean && rm -rf /var/lib/apt/lists/*'
  fi
  tar -C "$ROOTFS" -c . | "$DOCKER" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - python:3.11-slim-bookworm
fi
if ! have postgres:16-bookworm; then
  "$DOCKER" build --network host -t postgres:16-bookworm -f "$HERE/postgres.Dockerfile" "$HERE"
fi
if ! have haproxy:2.8-bookworm; then
  "$DOCKER" build --network host -t haproxy:2.8-bookworm -f "$HERE/haproxy.Dockerfile" "$HERE"
fi
"$DOCKER" image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E '^(python|postgres|haproxy):'
