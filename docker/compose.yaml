# coexist, replicated: PostgreSQL, a one-shot migration job, two service replicas sharing one
# artifact volume, HAProxy in front for REST (8000) and gRPC (50051), and — under the `ray`
# profile — a Ray head and worker with a training job.
#
#   docker compose -f docker/compose.yaml up -d --build        # the service
#   docker compose -f docker/compose.yaml --profile ray up -d  # plus the Ray cluster
#   docker compose -f docker/compose.yaml --profile ray run --rm train /plans/tiny.toml \
#       --ray-address ray-head:6379 --out /var/lib/coexist/runs
#
# Configuration comes only from COEXIST_* variables (set them in the shell or an .env file beside
# this file) and from two secrets, files you create and never commit (docs/deploying.md):
#   docker/secrets/postgres_password   the database password, one line
#   docker/secrets/database_url        postgresql+psycopg://coexist:<that password>@postgres:5432/coexist
# Checked without a Docker engine by docker/check.sh (run by tests/deploy/test_docker_files.py).

name: coexist

# One service builds the image (migrate, which runs first); the replicas run what it built.
x-coexist-image: &coexist-image
  image: ${COEXIST_IMAGE:-coexist:latest}

x-store-env: &store-env
  COEXIST_DATABASE_URL_FILE: /run/secrets/database_url
  COEXIST_ARTIFACT_ROOT: /var/lib/coexist/artifacts

x-replica: &replica
  <<: *coexist-image
  command: ["serve", "--host", "0.0.0.0", "--rest-port", "8000", "--grpc-port", "50051",
            "--grace", "${COEXIST_GRACE_S:-20}", "--log-level", "${COEXIST_LOG_LEVEL:-info}"]
  environment:
    <<: *store-env
    COEXIST_REQUIRE_INFER_TOKEN: ${COEXIST_REQUIRE_INFER_TOKEN:-true}
    COEXIST_RELOAD_INTERVAL_S: ${COEXIST_RELOAD_INTERVAL_S:-0.5}
    COEXIST_CACHE_BYTES: ${COEXIST_CACHE_BYTES:-536870912}
    COEXIST_TORCH_THREADS: ${COEXIST_TORCH_THREADS:-1}
    # /healthz and /readyz say 503 this long before the listeners close on SIGTERM (HAProxy
    # checks /healthz every second and takes a replica out after two failures)
    COEXIST_DRAIN_DELAY_S: ${COEXIST_DRAIN_DELAY_S:-3}
  secrets: [database_url]
  volumes:
    - artifacts:/var/lib/coexist/artifacts
  depends_on:
    postgres:
      condition: service_healthy
    migrate:
      condition: service_completed_successfully
  restart: unless-stopped
  # Longer than --grace: SIGTERM drains requests in flight before SIGKILL.
  stop_grace_period: 30s
  expose: ["8000", "50051"]

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: coexist
      POSTGRES_DB: coexist
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
    secrets: [postgres_password]
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U coexist -d coexist"]
      interval: 2s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  migrate:
    <<: *coexist-image
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["store", "upgrade"]
    environment:
      <<: *store-env
    secrets: [database_url]
    # `compose run --rm migrate store import …` writes artifacts the replicas must read
    volumes:
      - artifacts:/var/lib/coexist/artifacts
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  coexist-1:
    <<: *replica

  coexist-2:
    <<: *replica

  lb:
    image: haproxy:2.8-bookworm
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "${COEXIST_REST_PORT:-8000}:8000"
      - "${COEXIST_GRPC_PORT:-50051}:50051"
    depends_on:
      coexist-1:
        condition: service_started
      coexist-2:
        condition: service_started
    restart: unless-stopped

  # --- training on Ray (docker compose --profile ray ...) ------------------------------------
  ray-head:
    profiles: [ray]
    image: ${COEXIST_RAY_IMAGE:-coexist:ray}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        COEXIST_EXTRAS: serve,compiled,train,postgres,distributed
    entrypoint: ["coexist-entrypoint", "--", "ray"]
    command: ["start", "--head", "--port=6379", "--dashboard-host=0.0.0.0", "--block"]
    environment:
      <<: *store-env
    secrets: [database_url]
    volumes:
      - artifacts:/var/lib/coexist/artifacts
    shm_size: 2gb
    ports:
      - "${COEXIST_RAY_DASHBOARD_PORT:-8265}:8265"

  ray-worker:
    profiles: [ray]
    image: ${COEXIST_RAY_IMAGE:-coexist:ray}
    entrypoint: ["coexist-entrypoint", "--", "ray"]
    command: ["start", "--address=ray-head:6379", "--block"]
    environment:
      <<: *store-env
    secrets: [database_url]
    volumes:
      - artifacts:/var/lib/coexist/artifacts
    shm_size: 2gb
    depends_on:
      ray-head:
        condition: service_started

  train:
    profiles: [ray]
    image: ${COEXIST_RAY_IMAGE:-coexist:ray}
    entrypoint: ["coexist-entrypoint", "train"]
    # The plan's jobs run as Ray tasks on the cluster; each registers its versions in the store.
    command: ["/plans/tiny.toml", "--ray-address", "${COEXIST_RAY_ADDRESS:-ray-head:6379}",
              "--out", "/var/lib/coexist/runs", "--no-progress"]
    environment:
      <<: *store-env
    secrets: [database_url]
    volumes:
      - artifacts:/var/lib/coexist/artifacts
      - runs:/var/lib/coexist/runs
      - ${COEXIST_PLANS_DIR:-../trainer/plans}:/plans:ro
    depends_on:
      migrate:
        condition: service_completed_successfully
      ray-head:
        condition: service_started
    restart: "no"

volumes:
  pgdata:
  artifacts:
  runs:

secrets:
  postgres_password:
    file: ./secrets/postgres_password
  database_url:
    file: ./secrets/database_url
