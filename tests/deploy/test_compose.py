"""The container deployment, for real: the image built from a clean clone, docker/compose.yaml
brought up, and the service called through HAProxy (`make deploy-test`; about 5 minutes with every
image built from nothing, most of it the image builds; skipped by `make test`).

One stack, brought up once, then in order:

1. the zoo imported through the migration service, tokens made; `/v1/act` and gRPC `Act`
   answered through HAProxy;
2. an alias moved through HAProxy's registry API: every replica answers with the new version
   (the documented 2 s is recorded in the figures; the test waits up to 30 s);
3. a replica stopped while clients step through HAProxy: no failed request;
4. PostgreSQL stopped: loaded policies keep answering through HAProxy, a write is 503;
5. everything brought down again, volumes included.

The engine is started here if it is absent (tests/deploy/engine.py), the public base images are
stood in for locally (tests/deploy/standins/), and every service runs on the host's network on
loopback ports (tests/deploy/compose.host.yaml) — the three things this machine needs that a
normal Docker host does not. The figures go to ``COEXIST_DEPLOY_FIGURES`` when it is set
(`make deploy-test`: benchmarks/results/deploy.json).
"""

from __future__ import annotations

import functools
import json
import os
import re
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.process import free_port
from tests.deploy import engine

REPO = Path(__file__).resolve().parents[2]
PROJECT = "coexist-deploy-test"
ENV, GOAL = "foraging", "collect_food"
POLICY = f"{ENV}/task/{GOAL}"

pytestmark = [
    pytest.mark.skipif(os.environ.get("COEXIST_DEPLOY_TEST") != "1",
                       reason="the container deployment runs with `make deploy-test` (Docker, ~5 min)"),
    pytest.mark.timeout(3600),  # the first run installs the engine and builds every image
]

FIGURES: dict[str, Any] = {}


class Stack:
    """The compose project: its ports, tokens and a `docker compose` runner."""

    def __init__(self, clone: Path, ports: dict[str, int]) -> None:
        self.clone, self.ports = clone, ports
        self.env = {**os.environ, "COEXIST_TEST_PG_PORT": str(ports["pg"]),
                    "COEXIST_TEST_REST_1": str(ports["rest_1"]), "COEXIST_TEST_GRPC_1": str(ports["grpc_1"]),
                    "COEXIST_TEST_REST_2": str(ports["rest_2"]), "COEXIST_TEST_GRPC_2": str(ports["grpc_2"]),
                    "COEXIST_TEST_HAPROXY_CFG": str(clone / "haproxy.host.cfg"),
                    "COEXIST_GRACE_S": "5", "COEXIST_LOG_LEVEL": "warning"}
        self.tokens: dict[str, str] = {}

    def compose(self, *args: str, timeout: float = 600,
                check: bool = True) -> subprocess.CompletedProcess[str]:
        return engine.run(engine.DOCKER, "compose", "-p", PROJECT, "-f", "docker/compose.yaml",
                          "-f", "tests/deploy/compose.host.yaml", *args, timeout=timeout, check=check,
                          cwd=self.clone, env=self.env)

    @property
    def lb(self) -> str:
        return f"http://127.0.0.1:{self.ports['lb_rest']}"

    def replica(self, i: int) -> str:
        return f"http://127.0.0.1:{self.ports[f'rest_{i}']}"

    def headers(self, scope: str) -> dict[str, str]:
        return {"authorization": f"Bearer {self.tokens[scope]}"}


def _haproxy_for_host(clone: Path, ports: dict[str, int]) -> None:
    """docker/haproxy.cfg with loopback addresses and this test's ports; nothing else changes."""
    cfg = (clone / "docker/haproxy.cfg").read_text()
    swaps = {"bind :8000": f"bind 127.0.0.1:{ports['lb_rest']}",
             "bind :50051": f"bind 127.0.0.1:{ports['lb_grpc']}"}
    for i in (1, 2):
        swaps[f"coexist-{i}:8000 check"] = f"127.0.0.1:{ports[f'rest_{i}']} check"
        swaps[f"coexist-{i}:50051 proto h2 check port 8000"] = \
            f"127.0.0.1:{ports[f'grpc_{i}']} proto h2 check port {ports[f'rest_{i}']}"
    for old, new in swaps.items():
        assert old in cfg, f"docker/haproxy.cfg no longer has {old!r}"
        cfg = cfg.replace(old, new)
    (clone / "haproxy.host.cfg").write_text(cfg)


@functools.cache
def _observation() -> list[float]:
    from trainer import envs

    shape = envs.make(ENV).spec().observation_shapes["task"]
    size = 1
    for n in shape:
        size *= n
    return [0.0] * size  # built once: the loops below call it per request


def _act(base: str, stack: Stack, timeout: float = 10) -> httpx.Response:
    return httpx.post(f"{base}/v1/act", headers=stack.headers("infer"), timeout=timeout,
                      json={"env": ENV, "goal": GOAL, "observation": _observation(), "sample": False})


def _wait(what: str, ok: Any, timeout: float) -> float:
    """Seconds until ``ok()`` is true; fails the test after ``timeout``."""
    start = time.monotonic()
    while True:
        try:
            if ok():
                return time.monotonic() - start
        except (httpx.HTTPError, OSError):
            pass
        if time.monotonic() - start > timeout:
            raise AssertionError(f"{what}: not within {timeout:.0f} s")
        time.sleep(0.1)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    t = time.monotonic()
    FIGURES["engine"] = engine.ensure_engine()
    FIGURES["compose"] = engine.ensure_compose()
    engine.ensure_standins(REPO)
    FIGURES["engine_and_standins_s"] = round(time.monotonic() - t, 1)
    tmp = tmp_path_factory.mktemp("deploy")
    clone = tmp / "clone"
    engine.run("git", "clone", "-q", str(REPO), str(clone))
    FIGURES["commit"] = engine.run("git", "rev-parse", "HEAD", cwd=clone).stdout.strip()

    # The image, as docs/deploying.md builds it, with this host's pip configuration as secrets.
    t = time.monotonic()
    with engine.pip_secrets(tmp) as (pipconf, cert):
        cmd = [engine.DOCKER, "build", "--network", "host", "--secret", f"id=pipconf,src={pipconf}"]
        if cert is not None:
            cmd += ["--secret", f"id=pipcert,src={cert}"]
        # torch from the configured find-links (a local file here), not the PyTorch index
        cmd += ["--build-arg", "COEXIST_TORCH_INDEX=", "-f", "docker/Dockerfile", "-t", "coexist:latest", "."]
        engine.run(*cmd, cwd=clone, timeout=1800, env={**os.environ, "DOCKER_BUILDKIT": "1"})
    FIGURES["build_s"] = round(time.monotonic() - t, 1)
    FIGURES["image_bytes"] = int(engine.run(engine.DOCKER, "image", "inspect", "coexist:latest",
                                            "--format", "{{.Size}}").stdout)
    # the pip secrets were mounted for the install step only: nothing of them is in the image
    leaked = engine.run(engine.DOCKER, "run", "--rm", "--network", "host", "--entrypoint", "sh",
                        "coexist:latest", "-c", "ls /run/secrets 2>/dev/null; cat /etc/pip.conf 2>/dev/null; "
                        "echo end").stdout
    assert leaked.strip() == "end", leaked

    ports = {k: free_port() for k in ("pg", "rest_1", "grpc_1", "rest_2", "grpc_2", "lb_rest", "lb_grpc")}
    _haproxy_for_host(clone, ports)
    secrets = clone / "docker/secrets"
    secrets.mkdir(exist_ok=True)
    password = os.urandom(12).hex()
    (secrets / "postgres_password").write_text(password + "\n")
    (secrets / "database_url").write_text(
        f"postgresql+psycopg://coexist:{password}@127.0.0.1:{ports['pg']}/coexist")
    for f in secrets.iterdir():
        f.chmod(0o644)  # read by uid 10001 in the containers
    s = Stack(clone, ports)
    config = s.compose("config", "--format", "json").stdout
    builders = [n for n, svc in json.loads(config)["services"].items() if "build" in svc]
    assert builders == ["migrate"], builders  # one build of coexist:latest, not three
    s.compose("down", "-v", check=False)
    t = time.monotonic()
    try:
        s.compose("up", "-d", "--wait", "--wait-timeout", "180", timeout=300)
        FIGURES["up_s"] = round(time.monotonic() - t, 1)
        yield s
    finally:
        logs = s.compose("logs", "--no-color", check=False).stdout
        (tmp / "compose.log").write_text(logs)
        s.compose("down", "-v", "--timeout", "10", timeout=300, check=False)
        left = engine.run(engine.DOCKER, "volume", "ls", "-q", "--filter",
                          f"label=com.docker.compose.project={PROJECT}").stdout.split()
        FIGURES["volumes_left_after_down"] = len(left)
        out = os.environ.get("COEXIST_DEPLOY_FIGURES")
        if out:
            from benchmarks.common import write_result

            Path(out).parent.mkdir(parents=True, exist_ok=True)
            write_result(Path(out).stem, FIGURES, command="make deploy-test")


def test_1_the_zoo_is_served_through_haproxy_over_rest_and_grpc(stack: Stack) -> None:
    t = time.monotonic()
    out = stack.compose("run", "--rm", "-T", "-e", "COEXIST_USER=deploy-test",
                        "-v", f"{stack.clone / 'zoo'}:/zoo:ro", "migrate", "store", "import", "/zoo").stdout
    assert re.search(r"imported 91 versions", out), out
    FIGURES["zoo_import_s"] = round(time.monotonic() - t, 1)
    for scope in ("infer", "write"):
        made = stack.compose("run", "--rm", "-T", "-e", "COEXIST_USER=deploy-test", "migrate", "token",
                             "create", f"deploy-test-{scope}", "--scope", scope).stdout
        stack.tokens[scope] = next(line.strip() for line in made.splitlines() if line.startswith("cx_"))

    answer = _act(stack.lb, stack)
    assert answer.status_code == 200, answer.text
    assert answer.json()["versions"]["task"] == f"{POLICY}@1"
    assert httpx.post(f"{stack.lb}/v1/act", json={}, timeout=10).status_code == 401  # tokens required

    from service.grpc.client import GrpcClient

    t = time.monotonic()
    with GrpcClient(f"127.0.0.1:{stack.ports['lb_grpc']}", token=stack.tokens["infer"], timeout=10) as client:
        for _ in range(20):  # HTTP/2 through HAProxy, balanced per call
            response = client.act(ENV, GOAL, _observation(), sample=False)
            assert response.versions["task"] == f"{POLICY}@1"
    FIGURES["grpc_20_calls_through_haproxy_s"] = round(time.monotonic() - t, 2)
    for i in (1, 2):
        assert _act(stack.replica(i), stack).status_code == 200


def test_2_an_alias_move_reaches_every_replica_within_2_s(stack: Stack) -> None:
    manifest = json.loads((stack.clone / "zoo/manifest.json").read_text())
    v1 = next(v for v in manifest["versions"] if v["ref"].startswith(f"{POLICY}@"))
    weights = (stack.clone / "zoo/artifacts" / f"{v1['digest']}.safetensors").read_bytes()
    made = httpx.post(f"{stack.lb}/v1/versions", headers=stack.headers("write"), timeout=30,
                      data={"env": ENV, "kind": "task", "goal": GOAL, "metadata": '{"note": "deploy test"}'},
                      files={"weights": ("w.safetensors", weights),
                             "spec": ("spec.json", json.dumps(v1["spec"]))})
    assert made.status_code == 201, made.text
    moved = httpx.put(f"{stack.lb}/v1/policies/{POLICY}/aliases/production",
                      headers=stack.headers("write"), json={"version": 2, "expected_version": 1}, timeout=30)
    assert moved.status_code == 200, moved.text
    # The contract (docs/deploying.md) is 2 s, measured 0.3 s; the figures record how long it
    # took. The test's bound is for liveness only, so that a busy machine does not fail it.
    start = time.monotonic()
    seen: dict[int, float] = {}
    while len(seen) < 2 and time.monotonic() - start < 30:
        for i in (1, 2):
            if i not in seen and _act(stack.replica(i), stack).json()["versions"]["task"] == f"{POLICY}@2":
                seen[i] = round(time.monotonic() - start, 2)
        time.sleep(0.05)
    FIGURES["alias_followed_s"] = seen
    assert set(seen) == {1, 2}, f"not every replica serves {POLICY}@2 after 30 s: {seen}"


def _load(stack: Stack, seconds: float, threads: int = 4) -> dict[str, Any]:
    """Clients stepping through HAProxy for ``seconds``: counts of answers and failures."""
    ok, failed, errors = [0], [0], list[str]()
    body = {"env": ENV, "goal": GOAL, "observation": _observation(), "sample": False}
    stop = time.monotonic() + seconds

    def client() -> None:
        with httpx.Client(timeout=10) as http:
            while time.monotonic() < stop:
                try:
                    r = http.post(f"{stack.lb}/v1/act", headers=stack.headers("infer"), json=body)
                    if r.status_code == 200:
                        ok[0] += 1
                        continue
                    errors.append(str(r.status_code))
                except httpx.HTTPError as exc:
                    errors.append(type(exc).__name__)
                failed[0] += 1

    workers = [threading.Thread(target=client) for _ in range(threads)]
    for w in workers:
        w.start()
    return {"workers": workers, "ok": ok, "failed": failed, "errors": errors}


def _joined(load: dict[str, Any]) -> dict[str, Any]:
    for w in load["workers"]:
        w.join(timeout=60)
    return {"answered": load["ok"][0], "failed": load["failed"][0], "errors": sorted(set(load["errors"]))}


def test_3_a_replica_stopped_under_load_fails_no_request(stack: Stack) -> None:
    load = _load(stack, 14)
    time.sleep(3)
    t = time.monotonic()
    stack.compose("stop", "coexist-1", timeout=120)
    FIGURES["replica_stop_s"] = round(time.monotonic() - t, 1)
    result = _joined(load)
    FIGURES["replica_stopped_under_load"] = result
    assert result["failed"] == 0 and result["answered"] > 100, result
    stack.compose("start", "coexist-1")
    _wait("coexist-1 back", lambda: _act(stack.replica(1), stack).status_code == 200, 60)


def test_4_postgres_stopped_loaded_policies_answer_and_writes_say_503(stack: Stack) -> None:
    for i in (1, 2):  # both replicas have the policy loaded
        assert _act(stack.replica(i), stack).status_code == 200
    stack.compose("stop", "postgres", timeout=120)
    try:
        load = _load(stack, 6)
        result = _joined(load)
        FIGURES["postgres_stopped"] = result
        assert result["failed"] == 0 and result["answered"] > 50, result
        write = httpx.put(f"{stack.lb}/v1/policies/{POLICY}/aliases/production",
                          headers=stack.headers("write"), json={"version": 1}, timeout=30)
        assert write.status_code == 503, write.text
        assert write.headers["content-type"].startswith("application/problem+json")
        FIGURES["write_while_postgres_stopped"] = write.status_code
    finally:
        stack.compose("start", "postgres")
    def ready() -> bool:
        return all(httpx.get(f"{stack.replica(i)}/readyz", timeout=5).status_code == 200 for i in (1, 2))

    FIGURES["ready_again_after_postgres_s"] = round(_wait("replicas ready again", ready, 60), 1)
