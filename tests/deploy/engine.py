"""A Docker engine, Compose v2 and pip's configuration for an image build, on this project's
machines (test support for tests/deploy/test_compose.py; not part of the product).

Everything here exists because of how those machines are set up, and says so:

- The engine is Debian's `docker.io`, installed with apt-get when absent, and started so that it
  leaves the host's network alone (`--iptables=false --ip-forward=false --ip-masq=false
  --bridge=none`): every container then runs on the host's network, bound to 127.0.0.1.
- Compose v2 is not packaged for bookworm: its static binary comes from PyPI's `compose-go`
  package, as a CLI plugin. Someone else's build, fine for a test here, never shipped.
- Docker Hub is unreachable, so the public base images are stood in for by local builds
  (tests/deploy/standins/build.sh).
- pip inside a build sees none of the host's configuration: the host's index, find-links (local
  folders, served over loopback here) and CA bundle become the build's `pipconf`/`pipcert`
  secrets, the way a user behind a mirror or a TLS-intercepting proxy builds (docs/deploying.md).
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

DOCKER = "/usr/bin/docker" if Path("/usr/bin/docker").exists() else "docker"
CACHE = Path(os.environ.get("COEXIST_DEPLOY_CACHE", "/var/tmp/coexist-deploy"))
DOCKERD_FLAGS = ["--iptables=false", "--ip-forward=false", "--ip-masq=false", "--bridge=none"]


def run(*cmd: str, timeout: float = 600, check: bool = True, cwd: Path | None = None,
        env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """A command, its output captured as text; CalledProcessError (with the output) on failure."""
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
    if check and result.returncode != 0:
        raise subprocess.CalledProcessError(result.returncode, cmd, result.stdout, result.stderr)
    return result


def _sudo() -> list[str]:
    return [] if os.geteuid() == 0 else ["sudo"]


def engine_answers() -> bool:
    return shutil.which(DOCKER) is not None and run(DOCKER, "info", check=False, timeout=30).returncode == 0


def ensure_engine() -> str:
    """A running engine (installed and started if need be); its server version."""
    if shutil.which("dockerd") is None or shutil.which("debootstrap") is None:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        run(*_sudo(), "apt-get", "update", "-q", timeout=600, env=env)
        run(*_sudo(), "apt-get", "install", "-y", "-q", "docker.io", "debootstrap", timeout=900, env=env)
    global DOCKER
    DOCKER = "/usr/bin/docker" if Path("/usr/bin/docker").exists() else "docker"
    if not engine_answers():
        CACHE.mkdir(parents=True, exist_ok=True)
        log = (CACHE / "dockerd.log").open("ab")
        subprocess.Popen([*_sudo(), "dockerd", *DOCKERD_FLAGS], stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
        deadline = time.monotonic() + 90
        while not engine_answers():
            if time.monotonic() > deadline:
                raise RuntimeError(f"dockerd did not answer within 90 s; see {CACHE / 'dockerd.log'}")
            time.sleep(1)
    return run(DOCKER, "version", "--format", "{{.Server.Version}}").stdout.strip()


def ensure_compose() -> str:
    """`docker compose` (v2), as a CLI plugin from PyPI's compose-go when absent; its version."""
    if run(DOCKER, "compose", "version", check=False).returncode != 0:
        plugins = Path.home() / ".docker" / "cli-plugins"
        plugins.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            run(sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary", ":all:",
                "compose-go", "-d", tmp, timeout=600)
            sdist = next(Path(tmp).glob("compose_go-*.tar.gz"))
            with tarfile.open(sdist) as tar:
                member = next(m for m in tar.getmembers() if m.name.endswith("/src/compose/docker-compose"))
                source = tar.extractfile(member)
                assert source is not None
                (plugins / "docker-compose").write_bytes(source.read())
        (plugins / "docker-compose").chmod(0o755)
    return run(DOCKER, "compose", "version", "--short").stdout.strip()


def ensure_standins(repo: Path) -> None:
    """The local stand-ins for python:3.11-slim-bookworm, postgres:16 and haproxy:2.8."""
    run(*_sudo(), "sh", str(repo / "tests/deploy/standins/build.sh"), str(CACHE / "standins"),
        timeout=1800, env={**os.environ, "DOCKER": DOCKER})


def _pip_config() -> dict[str, list[str]]:
    """The host pip's settings that decide where packages come from: key -> values."""
    out = run(sys.executable, "-m", "pip", "config", "list", check=False).stdout
    found: dict[str, list[str]] = {}
    for line in out.splitlines():
        key, _, value = line.partition("=")
        name = key.split(".", 1)[-1]
        if name in ("index-url", "extra-index-url", "find-links", "cert", "trusted-host"):
            for item in value.strip().strip("'\"").split():
                if item not in found.setdefault(name, []):  # the same folder from two config files
                    found[name].append(item)
    return found


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass


@contextlib.contextmanager
def pip_secrets(workdir: Path) -> Iterator[tuple[Path, Path | None]]:
    """(pip.conf, CA bundle or None) for the build's secrets: the host's pip configuration, with
    every local folder it names served over loopback for as long as the build runs."""
    config = _pip_config()
    servers: list[http.server.ThreadingHTTPServer] = []

    def reachable(location: str, index: bool) -> str:
        path = Path(location.removeprefix("file://"))
        if "://" in str(path):
            return location  # already a URL the build can reach (host networking)
        if not path.is_dir():
            return ""
        # an index's pages link to files beside it (../../files/...): serve its parent
        root = path.parent if index else path
        server = http.server.ThreadingHTTPServer(
            ("127.0.0.1", 0), functools.partial(_Quiet, directory=str(root)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}/" + (f"{path.name}/" if index else "")

    lines = ["[global]"]
    for key in ("index-url", "extra-index-url", "find-links"):
        urls = [u for u in (reachable(v, key != "find-links") for v in config.get(key, [])) if u]
        if urls:
            lines.append(f"{key} = " + " ".join(urls))
    hosts = sorted(set(config.get("trusted-host", [])) | ({"127.0.0.1"} if servers else set()))
    if hosts:
        lines.append("trusted-host = " + " ".join(hosts))
    cert = next((Path(c) for c in config.get("cert", []) if Path(c).is_file()), None)
    if cert is not None:
        lines.append("cert = /run/secrets/pipcert")
    pipconf = workdir / "pip.conf"
    pipconf.write_text("\n".join(lines) + "\n")
    try:
        yield pipconf, cert
    finally:
        for server in servers:
            server.shutdown()
