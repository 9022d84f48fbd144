# coexist: the serving image (`coexist serve`, the default, and the migration job `coexist store
# upgrade`), with the serve and postgres extras only; the same file builds a training image.
#
#   docker build -f docker/Dockerfile -t coexist:latest .
#   docker build -f docker/Dockerfile --build-arg COEXIST_EXTRAS=serve,train,postgres,distributed -t coexist:ray .
#
# Built from the repository root with BuildKit (the default builder since Docker 23; on 20.10 set
# DOCKER_BUILDKIT=1). No `# syntax=` line: the builder's own Dockerfile frontend is used, so
# nothing is fetched from a registry but the base image. No configuration is baked in: everything
# comes from COEXIST_* variables and secrets at run time (see docs/deploying.md).
#
# Behind a package mirror or a TLS-intercepting proxy, hand pip its configuration as build
# secrets; they are mounted for the install step only and never stored in a layer:
#   docker build --secret id=pipconf,src=$HOME/.config/pip/pip.conf \
#                --secret id=pipcert,src=/etc/ssl/certs/corp-ca.pem -f docker/Dockerfile .

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: compilers allowed here, never in the final image --------------------------------------
FROM ${PYTHON_IMAGE} AS build
# On a normal build host pip takes the CPU build of torch==2.13.0 from the PyTorch CPU wheel index
# (the default below). On this project's own machines that wheel is a local file that pip finds
# through its configured find-links; docker/build-steps.sh then installs it offline with
# COEXIST_TORCH_INDEX unset, which is how tests/deploy/test_docker_files.py runs these same steps.
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
# Before any ARG: every variant of the image shares this layer.
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*
ARG COEXIST_TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG COEXIST_EXTRAS=serve,compiled,postgres
WORKDIR /src
COPY pyproject.toml README.md requirements.lock.txt ./
COPY policy_store ./policy_store
COPY service ./service
COPY trainer ./trainer
COPY docker/build-steps.sh /usr/local/bin/coexist-build-steps
# The very script the test suite runs: the image's build and the tested build are one. The pip
# secrets, when given, are files under /run/secrets for this step only (build-steps.sh uses them).
RUN --mount=type=secret,id=pipconf --mount=type=secret,id=pipcert \
    COEXIST_TORCH_INDEX="${COEXIST_TORCH_INDEX}" COEXIST_EXTRAS="${COEXIST_EXTRAS}" \
    COEXIST_TRIM_TORCH=1 PYTHON=python3.11 coexist-build-steps /opt/coexist /src

# --- runtime: the virtual environment, a non-root user, nothing else ------------------------------
FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="coexist" \
      org.opencontainers.image.description="Policy store and entropy-blending inference service"
RUN groupadd --system --gid 10001 coexist \
 && useradd --system --uid 10001 --gid coexist --home-dir /home/coexist --create-home coexist \
 && mkdir -p /var/lib/coexist/artifacts /var/lib/coexist/runs \
 && chown -R coexist:coexist /var/lib/coexist
COPY --from=build /opt/coexist /opt/coexist
COPY docker/entrypoint.sh /usr/local/bin/coexist-entrypoint
ENV PATH=/opt/coexist/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER coexist
WORKDIR /home/coexist
VOLUME ["/var/lib/coexist/artifacts"]
EXPOSE 8000 50051
# Liveness only (the process answers): /readyz, which also reports a degraded store, is for
# load balancers and alerts, and a degraded replica must keep serving what it has loaded.
# The port is COEXIST_HEALTH_PORT's, so a replica started on another --rest-port checks itself.
ENV COEXIST_HEALTH_PORT=8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('COEXIST_HEALTH_PORT', '8000'), timeout=2)"]
# `coexist` after turning COEXIST_*_FILE secrets into COEXIST_* variables.
ENTRYPOINT ["coexist-entrypoint"]
# 0.0.0.0 inside the container: off loopback, /v1/act needs an infer token unless
# COEXIST_REQUIRE_INFER_TOKEN=false says otherwise. The grace (8 s) fits inside `docker stop`'s
# default 10 s before SIGKILL; compose gives its replicas longer (stop_grace_period).
CMD ["serve", "--host", "0.0.0.0", "--rest-port", "8000", "--grpc-port", "50051", "--grace", "8"]
