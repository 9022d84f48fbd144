"""docker/ without a Docker engine: the static checks of docker/check.sh, and the image's build
steps (docker/build-steps.sh, which the Dockerfile RUNs) run into a fresh virtual environment whose
result must answer `coexist --help` and serve /healthz.

The build test needs the package index pip is configured with (here: local files, offline);
``COEXIST_SKIP_BUILD_TEST=1`` skips it on a machine without one. CI runs it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.process import free_port

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
# What the Dockerfile's build stage copies into /src (and the root .dockerignore lets through).
BUILD_CONTEXT = ("pyproject.toml", "README.md", "requirements.lock.txt", "policy_store", "service", "trainer")


def _check(docker_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["sh", str(docker_dir / "check.sh"), sys.executable],
                          capture_output=True, text=True, timeout=60)


def test_check_script_passes_on_the_committed_files() -> None:
    result = _check(DOCKER)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "ok" in result.stdout


@pytest.mark.parametrize(("old", "new", "complaint"), [
    ("    migrate:\n      condition: service_completed_successfully\n  restart: unless-stopped",
     "    migrat:\n      condition: service_completed_successfully\n  restart: unless-stopped",
     "'migrat' is not a service"),
    ("    secrets: [postgres_password]", "    secrets: [postgres_pasword]",
     "'postgres_pasword' is not a defined secret"),
    ("      - pgdata:/var/lib/postgresql/data", "      - pg-data:/var/lib/postgresql/data",
     "'pg-data' is not a defined volume"),
    ("  COEXIST_DATABASE_URL_FILE: /run/secrets/database_url",
     "  COEXIST_DATABASE_URL: postgresql+psycopg://coexist:hunter2@postgres:5432/coexist",
     "a password in plain text"),
], ids=["depends_on", "secret", "volume", "plain-password"])
def test_check_script_catches_a_broken_compose_file(tmp_path: Path, old: str, new: str,
                                                    complaint: str) -> None:
    for name in BUILD_CONTEXT:
        (tmp_path / name).symlink_to(REPO / name)
    shutil.copytree(DOCKER, tmp_path / "docker", ignore=shutil.ignore_patterns("secrets"))
    compose = tmp_path / "docker" / "compose.yaml"
    text = compose.read_text()
    assert old in text
    compose.write_text(text.replace(old, new, 1))
    result = _check(tmp_path / "docker")
    assert result.returncode != 0
    assert complaint in result.stderr, result.stderr


def test_entrypoint_turns_secret_files_into_coexist_variables(tmp_path: Path) -> None:
    secret = tmp_path / "database_url"
    secret.write_text("postgresql+psycopg://coexist:s3cret@postgres:5432/coexist\n")
    env = {"PATH": os.environ["PATH"], "COEXIST_DATABASE_URL_FILE": str(secret)}
    shown = subprocess.run([str(DOCKER / "entrypoint.sh"), "--", "sh", "-c",
                            'echo "$COEXIST_DATABASE_URL|${COEXIST_DATABASE_URL_FILE:-unset}"'],
                           env=env, capture_output=True, text=True, timeout=30)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.strip() == "postgresql+psycopg://coexist:s3cret@postgres:5432/coexist|unset"
    env["COEXIST_DATABASE_URL_FILE"] = str(tmp_path / "missing")
    refused = subprocess.run([str(DOCKER / "entrypoint.sh"), "--", "true"], env=env,
                             capture_output=True, text=True, timeout=30)
    assert refused.returncode == 2 and "cannot be read" in refused.stderr


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("COEXIST_SKIP_BUILD_TEST") == "1",
                    reason="COEXIST_SKIP_BUILD_TEST=1: the image's build steps are not run")
def test_build_steps_make_an_environment_that_serves(tmp_path: Path) -> None:
    src, venv = tmp_path / "src", tmp_path / "venv"
    src.mkdir()
    for name in BUILD_CONTEXT:  # the Dockerfile's COPY lines: a clean tree, no egg-info, no .venv
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(source, src / name)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COEXIST_", "VIRTUAL_ENV"))}
    env["PYTHON"] = "python3.11"
    built = subprocess.run(["sh", str(DOCKER / "build-steps.sh"), str(venv), str(src)], env=env,
                           cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]

    py = venv / "bin" / "python"
    probe = subprocess.run(
        [str(py), "-c", "import torch, service, policy_store; print(torch.__version__, service.__file__)"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, probe.stderr
    version, location = probe.stdout.split()
    assert version.startswith("2.13.0") and "+cpu" in version
    assert location.startswith(str(venv)), "the project must be installed, not linked to the source"
    assert not (venv / "bin" / "pytest").exists(), "the image gets no dev tools"
    lean = subprocess.run(
        [str(py), "-c", "import importlib.util as u; print([m for m in ('pettingzoo', 'matplotlib', "
                        "'ray', 'lbforaging', 'fastapi', 'psycopg') if u.find_spec(m)])"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert lean.stdout.strip() == "['fastapi', 'psycopg']", "a serving image carries no trainer"

    # The image's entry point, with the database URL given as a secret file.
    store_dir = tmp_path / "data"
    store_dir.mkdir()
    secret = tmp_path / "database_url"
    secret.write_text(f"sqlite:///{store_dir / 'store.sqlite'}\n")
    run_env = {**env, "PATH": f"{venv / 'bin'}:{env.get('PATH', '')}",
               "COEXIST_DATABASE_URL_FILE": str(secret),
               "COEXIST_ARTIFACT_ROOT": str(store_dir / "artifacts")}
    entry = [str(DOCKER / "entrypoint.sh")]
    helped = subprocess.run([*entry, "--help"], env=run_env, cwd=tmp_path, capture_output=True,
                            text=True, timeout=60)
    assert helped.returncode == 0 and "serve" in helped.stdout and "train" in helped.stdout
    migrated = subprocess.run([*entry, "store", "upgrade"], env=run_env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
    assert migrated.returncode == 0, migrated.stdout + migrated.stderr

    port = free_port()
    server = subprocess.Popen([*entry, "serve", "--rest-port", str(port), "--grpc-port", "0",
                               "--grace", "2", "--log-level", "warning"], env=run_env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert server.poll() is None, server.stdout.read().decode() if server.stdout else ""
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "the built environment did not serve /healthz"
                time.sleep(0.2)
        assert health.status_code == 200 and health.json() == {"status": "ok"}
        assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(timeout=10)
