# Laid over docker/compose.yaml by tests/deploy/test_compose.py, for a Docker engine run with
# --bridge=none (this project's machines: docs/deploying.md): every service on the host's
# network, bound to 127.0.0.1, each on its own port. Only addresses and ports change; the images,
# commands' other flags, volumes, secrets, health checks and dependencies are compose.yaml's.
# HAProxy reads a copy of docker/haproxy.cfg with the same addresses and ports substituted.
services:
  postgres:
    network_mode: host
    environment:
      PGPORT: "${COEXIST_TEST_PG_PORT}"
    command: ["postgres", "-c", "listen_addresses=127.0.0.1"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U coexist -d coexist"]
  migrate:
    network_mode: host
  coexist-1:
    network_mode: host
    expose: !reset []
    command: ["serve", "--host", "127.0.0.1", "--rest-port", "${COEXIST_TEST_REST_1}",
              "--grpc-port", "${COEXIST_TEST_GRPC_1}", "--grace", "${COEXIST_GRACE_S:-20}",
              "--log-level", "${COEXIST_LOG_LEVEL:-info}"]
    environment:
      COEXIST_HEALTH_PORT: "${COEXIST_TEST_REST_1}"
  coexist-2:
    network_mode: host
    expose: !reset []
    command: ["serve", "--host", "127.0.0.1", "--rest-port", "${COEXIST_TEST_REST_2}",
              "--grpc-port", "${COEXIST_TEST_GRPC_2}", "--grace", "${COEXIST_GRACE_S:-20}",
              "--log-level", "${COEXIST_LOG_LEVEL:-info}"]
    environment:
      COEXIST_HEALTH_PORT: "${COEXIST_TEST_REST_2}"
  lb:
    network_mode: host
    ports: !reset []
    volumes: !override
      - ${COEXIST_TEST_HAPROXY_CFG}:/usr/local/etc/haproxy/haproxy.cfg:ro
