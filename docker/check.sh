#!/bin/sh
# What can be checked of docker/ without a Docker engine (tests/deploy/test_docker_files.py runs
# this; so can anyone: `sh docker/check.sh [PYTHON]`):
#   - compose.yaml parses; every depends_on, volume, secret and profile names something defined;
#     bind-mounted files exist; only COEXIST_* variables (and secrets) configure coexist's services;
#   - haproxy.cfg's servers are the compose replicas on their exposed ports (and `haproxy -c`
#     accepts the file when haproxy is installed);
#   - the Dockerfile RUNs build-steps.sh, copies only files that exist, ends as a non-root user
#     with a health check, and installs no build tools in its final stage; it has no `# syntax=`
#     line, no COEXIST_* ARG before the apt-get layer, and takes pip's configuration as a secret;
#   - one root .dockerignore lets through exactly what is copied; one service builds each image;
#     every service with an artifact root has it on a volume; gRPC servers checked on the REST
#     port are checked over HTTP/1.1;
#   - the shell scripts parse.
# The build itself (build-steps.sh into a fresh virtual environment, then a smoke test) is run
# by the test, which takes a minute.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
PYTHON=${1:-python3}

for script in build-steps.sh entrypoint.sh check.sh; do
  sh -n "$HERE/$script"
done

"$PYTHON" - "$HERE" <<'PY'
import re
import sys
from pathlib import Path

import yaml

here = Path(sys.argv[1])
problems: list[str] = []
compose = yaml.safe_load((here / "compose.yaml").read_text())
services = compose.get("services") or {}
volumes = set(compose.get("volumes") or {})
secrets = compose.get("secrets") or {}
if not services:
    problems.append("compose.yaml defines no services")
COEXIST_IMAGES = ("coexist:", "${COEXIST_IMAGE", "${COEXIST_RAY_IMAGE")
ALLOWED_OTHER_VARS: set[str] = set()  # e.g. a variable read by Ray itself, not a coexist setting


def default_of(text: str) -> str:
    """${VAR:-default} -> default (what compose substitutes when VAR is unset)."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", text)


for name, svc in services.items():
    where = f"services.{name}"
    if "image" not in svc and "build" not in svc:
        problems.append(f"{where}: neither image nor build")
    deps = svc.get("depends_on") or {}
    for dep, cond in (deps.items() if isinstance(deps, dict) else ((d, None) for d in deps)):
        if dep not in services:
            problems.append(f"{where}.depends_on: {dep!r} is not a service")
        elif cond is not None and cond.get("condition") not in (
                "service_started", "service_healthy", "service_completed_successfully"):
            problems.append(f"{where}.depends_on.{dep}: unknown condition {cond.get('condition')!r}")
        elif cond is not None and cond.get("condition") == "service_healthy" \
                and "healthcheck" not in services[dep]:
            problems.append(f"{where}.depends_on.{dep}: waits for health, but {dep} has no healthcheck")
        if dep in services and set(services[dep].get("profiles") or []) - set(svc.get("profiles") or []):
            problems.append(f"{where}.depends_on: {dep!r} is only in a profile {name!r} is not in")
    for mount in svc.get("volumes") or []:
        source = (mount.get("source") if isinstance(mount, dict) else default_of(str(mount)).split(":")[0])
        if source.startswith((".", "/")):
            if not (here / source).exists():
                problems.append(f"{where}.volumes: bind source {source} does not exist")
        elif source not in volumes:
            problems.append(f"{where}.volumes: {source!r} is not a defined volume")
    for sec in svc.get("secrets") or []:
        sec_name = sec["source"] if isinstance(sec, dict) else sec
        if sec_name not in secrets:
            problems.append(f"{where}.secrets: {sec_name!r} is not a defined secret")
    env = svc.get("environment") or {}
    env = env if isinstance(env, dict) else dict(e.split("=", 1) for e in env)
    for key, value in env.items():
        if re.search(r"://[^/\s:@]+:[^@\s]+@", str(value)):
            problems.append(f"{where}.environment.{key}: a password in plain text; use a secret")
        if key.endswith("_FILE") and str(value).startswith("/run/secrets/"):
            if str(value).removeprefix("/run/secrets/") not in (svc.get("secrets") or []):
                problems.append(f"{where}.environment.{key}: {value} is not a secret of this service")
    image = str(svc.get("image", ""))
    if image.startswith(COEXIST_IMAGES):
        odd = [k for k in env if not k.startswith("COEXIST_") and k not in ALLOWED_OTHER_VARS]
        if odd:
            problems.append(f"{where}.environment: not COEXIST_* variables: {odd}")
for sec_name, sec in secrets.items():
    if not str(sec.get("file", "")).startswith("./secrets/"):
        problems.append(f"secrets.{sec_name}: expected a file under docker/secrets/ (git-ignored)")
used_volumes = {default_of(str(m)).split(":")[0] for s in services.values() for m in s.get("volumes") or []}
for vol in volumes - used_volumes:
    problems.append(f"volumes.{vol}: defined but no service mounts it")

replicas = [n for n, s in services.items()
            if str(s.get("image", "")).startswith(COEXIST_IMAGES) and (s.get("command") or [""])[0] == "serve"]
if len(replicas) < 2:
    problems.append(f"expected two or more service replicas, found {replicas}")
artifact_mounts = {tuple(sorted(services[r].get("volumes") or [])) for r in replicas}
if len(artifact_mounts) != 1:
    problems.append("the replicas do not share one artifact volume")

haproxy = (here / "haproxy.cfg").read_text()
servers = re.findall(r"^\s*server\s+(\S+)\s+([^:\s]+):(\d+)", haproxy, flags=re.M)
if {host for _, host, _ in servers} != set(replicas):
    problems.append(f"haproxy.cfg balances {sorted({h for _, h, _ in servers})}, compose runs {replicas}")
for _, host, port in servers:
    if host in services and port not in [str(p) for p in services[host].get("expose") or []]:
        problems.append(f"haproxy.cfg: {host}:{port} is not a port {host} exposes")
lb = [n for n, s in services.items() if "haproxy" in str(s.get("image", ""))]
if not lb:
    problems.append("no load balancer service")

dockerfile = (here / "Dockerfile").read_text()
stages = re.split(r"^FROM\s", dockerfile, flags=re.M)
final = stages[-1]
root = here.parent
for src in re.findall(r"^COPY\s+(?!--from)(\S+)", dockerfile, flags=re.M):
    if not (root / src).exists():
        problems.append(f"Dockerfile: COPY {src}: no such file in the build context")
if "coexist-build-steps" not in dockerfile or "COPY docker/build-steps.sh" not in dockerfile:
    problems.append("Dockerfile: the build stage must RUN docker/build-steps.sh")
for must, why in (("HEALTHCHECK", "a health check"), ("/healthz", "the health check on /healthz"),
                  ("ENTRYPOINT", "an entry point")):
    if must not in final:
        problems.append(f"Dockerfile: the final stage lacks {why}")
users = re.findall(r"^USER\s+(\S+)", final, flags=re.M)
if not users or users[-1] in ("root", "0"):
    problems.append("Dockerfile: the final stage must run as a non-root user")
if re.search(r"build-essential|gcc|apt-get install", final):
    problems.append("Dockerfile: build tools installed in the final stage")
ignore_file = root / ".dockerignore"  # the classic builder reads only this one
if (here / "Dockerfile.dockerignore").exists():
    problems.append("docker/Dockerfile.dockerignore: only BuildKit reads it; keep one .dockerignore at the root")
ignore = ignore_file.read_text() if ignore_file.exists() else ""
if not ignore.lstrip().startswith("#") or "\n*\n" not in f"\n{ignore}":
    problems.append(".dockerignore must exclude everything (`*`) and let through what is copied")
for src in re.findall(r"^COPY\s+(?!--from)(\S+)", dockerfile, flags=re.M):
    if f"!{src.rstrip('/')}" not in ignore.replace("/\n", "\n"):
        problems.append(f".dockerignore leaves out {src}, which the Dockerfile copies")
if re.search(r"^#\s*syntax\s*=", dockerfile, flags=re.M):
    problems.append("Dockerfile: a `# syntax=` line makes BuildKit fetch a frontend from a registry")
build_stage = stages[1] if len(stages) > 2 else ""
apt_at = build_stage.find("apt-get install")
for arg in re.finditer(r"^ARG\s+(COEXIST_\w+)", build_stage, flags=re.M):
    if 0 <= arg.start() < apt_at:
        problems.append(f"Dockerfile: ARG {arg.group(1)} before the apt-get layer rebuilds it per variant")
if "--mount=type=secret,id=pipconf" not in dockerfile:
    problems.append("Dockerfile: the install step takes no pip configuration (secret id=pipconf)")
builders: dict[str, list[str]] = {}
for name, svc in services.items():
    if "build" in svc:
        builders.setdefault(default_of(str(svc.get("image", name))), []).append(name)
for image, names in builders.items():
    if len(names) > 1:
        problems.append(f"compose: {names} all build {image}; one service should, the rest use it")
for name, svc in services.items():
    env = svc.get("environment") or {}
    root_dir = env.get("COEXIST_ARTIFACT_ROOT") if isinstance(env, dict) else None
    if root_dir and not any(default_of(str(m)).split(":")[1:2] == [root_dir]
                            for m in svc.get("volumes") or []):
        problems.append(f"services.{name}: COEXIST_ARTIFACT_ROOT {root_dir} is not on a volume")
for line in re.findall(r"^\s*server\s.*$", haproxy, flags=re.M):
    if " proto h2" in line and re.search(r"\bcheck port\b", line) and "check-proto h1" not in line:
        problems.append(f"haproxy.cfg: `{line.strip()}` checks an HTTP/1.1 port speaking h2 "
                        "(add check-proto h1)")

if problems:
    print("docker/ check failed:", *problems, sep="\n  ", file=sys.stderr)
    raise SystemExit(1)
print(f"compose: {len(services)} services, {len(volumes)} volumes, {len(secrets)} secrets; "
      f"haproxy: {len(servers)} servers; Dockerfile: {len(stages) - 1} stages: ok")
PY

if command -v haproxy >/dev/null 2>&1; then
  haproxy -c -q -f "$HERE/haproxy.cfg"
  echo "haproxy -c: ok"
else
  echo "haproxy not installed: haproxy.cfg syntax not checked"
fi
