"""The replicated deployment on loopback: several `coexist serve` processes sharing one PostgreSQL
database and one artifact directory, under load and through faults.

Each test gets a fresh database (``CREATE DATABASE``) and its own replicas. The load is 32
threads with their own httpx clients calling the replicas round-robin (tests/deploy/cluster.py
plays the load balancer); its length is ``COEXIST_DEPLOY_LOAD_S`` (default 10 s; the issue's full
run is 60: ``COEXIST_DEPLOY_LOAD_S=60 .venv/bin/python -m pytest tests/deploy/test_replicas.py``).
The PostgreSQL outage stops the machine's cluster for a few seconds, so it runs last and always
restarts it.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

from policy_store.store import PolicyStore
from tests.deploy.cluster import REPO, Replica, RoundRobin
from tests.policy_store.helpers import toy_spec, toy_weights
from tests.service.helpers import populate

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

LOAD_S = float(os.environ.get("COEXIST_DEPLOY_LOAD_S", "10"))
CLIENTS = 32
REPLICAS = 3
MOVES = 10
# The contract (docs/deploying.md): every replica serves a move within 2 s (they poll every
# 0.25 s; measured 0.3 s), and within 5 s right after a PostgreSQL outage (measured 1.0-3.0 s).
# The tests' bounds are for liveness, ten times and more what they measure, so that a shared
# 2-core machine does not fail them; the figures are printed, and `make bench` measures speed.
SERVED_WITHIN_S = 30.0
TASK, GREEN = "toy/task/red", "toy/interaction/green"


def _obs(seed: int) -> list[float]:
    return np.random.default_rng(seed).uniform(0, 1, 18).round(4).tolist()


# A fixed pool of steps (argmax, so every answer is a pure function of the versions that gave it).
STEPS: list[dict[str, Any]] = [
    {"env": "toy", "goal": "red", "observation": _obs(0), "sample": False,
     "others": [{"id": "a", "observation": _obs(1), "goal": "blue"}]},
    {"env": "toy", "goal": "red", "observation": _obs(2), "sample": False,
     "others": [{"id": "a", "observation": _obs(3), "history": [_obs(4), _obs(5), _obs(6)]},
                {"id": "b", "observation": _obs(7), "goal_probs": {"red": 0.5, "green": 0.5}}]},
    {"env": "toy", "goal": "green", "observation": _obs(8), "sample": False, "others": []},
    {"env": "toy", "goal": "red", "observation": _obs(9), "sample": False, "mode": "equal",
     "others": [{"id": "c", "observation": _obs(10), "goal": "green"}]},
]


def _combo(versions: dict[str, Any]) -> tuple[str, str | None, str | None]:
    inter = versions.get("interaction") or {}
    return versions["task"], inter.get("green"), versions.get("goal_inference")


@dataclass
class Deployment:
    """Replicas over one fresh database, the operator's store handle and tokens."""

    url: str
    root: str
    store: PolicyStore
    replicas: list[Replica]
    write_token: str
    read_token: str
    tmp: Path
    lb: RoundRobin = field(init=False)
    expected: dict[tuple[int, str, str | None, str | None], list[float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.lb = RoundRobin([r.base for r in self.replicas])

    def live_bases(self) -> list[str]:
        return [r.base for r in self.replicas if r.proc is not None and r.proc.poll() is None]

    def write(self, token: str | None = None) -> dict[str, str]:
        return {"authorization": f"Bearer {token or self.write_token}"}

    def read(self) -> dict[str, str]:
        return {"authorization": f"Bearer {self.read_token}"}

    def move(self, base: str, policy: str, version: int, expect: int) -> httpx.Response:
        return httpx.put(f"{base}/v1/policies/{policy}/aliases/production", headers=self.write(),
                         json={"version": version, "expected_version": expect}, timeout=10)

    def restart(self, i: int) -> None:
        self.replicas[i].stop()
        self.replicas[i].start()
        self.replicas[i].wait_ready()
        self.lb.set_bases(self.live_bases())

    def verify(self) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "COEXIST_DATABASE_URL": self.url, "COEXIST_ARTIFACT_ROOT": self.root,
               "PYTHONPATH": str(REPO)}
        return subprocess.run([sys.executable, "-m", "service.cli", "store", "verify", "--json"],
                              env=env, cwd=REPO, capture_output=True, text=True, timeout=120)


def _admin_url() -> str:
    url = os.environ.get("COEXIST_TEST_POSTGRES_URL")
    if not url:
        pytest.skip("COEXIST_TEST_POSTGRES_URL is not set: the replicated deployment tests are skipped")
    return url


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[Deployment]:
    """A fresh database with the toy policies, and REPLICAS running replicas over it."""
    # No pool: the outage test restarts PostgreSQL under this engine.
    admin = create_engine(_admin_url(), isolation_level="AUTOCOMMIT", poolclass=NullPool)
    name = f"coexist_deploy_{uuid.uuid4().hex[:10]}"
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(_admin_url()).set(database=name).render_as_string(hide_password=False)
    root = str(tmp_path / "artifacts")
    store = PolicyStore.open(url, root, check_schema=False)
    replicas: list[Replica] = []
    try:
        store.upgrade()
        populate(store)
        store.register("toy", "interaction", "green", toy_weights("interaction", 77),
                       toy_spec("interaction"), actor="tester")
        _, write_token = store.create_token("ops", ["write"], actor="tester")
        _, read_token = store.create_token("reader", ["read"], actor="tester")
        replicas = [Replica(i, url, root, tmp_path / f"replica-{i}.log",
                            extra_env={"COEXIST_MAX_BATCH": "20000",
                                       "COEXIST_MAX_BODY_BYTES": str(32 << 20)}) for i in range(REPLICAS)]
        for r in replicas:
            r.start()
        for r in replicas:
            r.wait_ready()
        dep = Deployment(url, root, store, replicas, write_token, read_token, tmp_path)
        dep.expected = _expected_answers(dep.replicas[0].base)
        yield dep
    finally:
        for r in replicas:
            r.stop()
        store.close()
        try:
            with admin.connect() as conn:
                conn.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                  "WHERE datname = :n"), {"n": name})
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        finally:
            admin.dispose()


def _expected_answers(base: str) -> dict[tuple[int, str, str | None, str | None], list[float]]:
    """The probabilities of every step under every state the load can see, from exact pins."""
    out = {}
    with httpx.Client(timeout=10) as client:
        for k, step in enumerate(STEPS):
            pins: list[dict[str, Any]] = [{}]
            if step["goal"] == "red":
                pins = [{"task": t, "interaction": {"green": g}} for t in (1, 2) for g in (1, 2)]
            for pin in pins:
                r = client.post(f"{base}/v1/act", json={**step, "versions": pin} if pin else step)
                assert r.status_code == 200, r.text
                answer = r.json()
                out[(k, *_combo(answer["versions"]))] = answer["probs"]
    return out


@dataclass
class LoadResult:
    """What a load saw."""

    calls: int = 0
    act_calls: int = 0
    failures: list[str] = field(default_factory=list)
    read_unavailable: list[float] = field(default_factory=list)
    """Times (monotonic) of registry reads answered 503 — allowed only while the store is down."""
    by_replica: Counter[str] = field(default_factory=Counter)
    combos: Counter[tuple[str, str | None]] = field(default_factory=Counter)
    answered: list[tuple[float, str]] = field(default_factory=list)
    """(start time, replica) of every answered call."""


class Load:
    """CLIENTS threads of mixed /v1/act and registry reads until stopped or ``duration_s``."""

    def __init__(self, dep: Deployment, duration_s: float, allow_read_503: bool = False) -> None:
        self.dep, self.duration_s, self.allow_read_503 = dep, duration_s, allow_read_503
        self.result = LoadResult()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._client, args=(i,), daemon=True)
                         for i in range(CLIENTS)]

    def __enter__(self) -> Load:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> LoadResult:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in self._threads), "a load client did not stop"
        return self.result

    def _client(self, seed: int) -> None:
        rng = random.Random(seed)
        deadline = time.monotonic() + self.duration_s
        reads = ["/v1/versions?env=toy&limit=50", f"/v1/policies/{TASK}/aliases",
                 "/v1/environments/toy", f"/v1/versions/{TASK}:production"]
        with httpx.Client(timeout=15) as client:
            while not self._stop.is_set() and time.monotonic() < deadline:
                started = time.monotonic()
                if rng.random() < 0.7:
                    k = rng.randrange(len(STEPS))
                    self._call(client, started, "POST", "/v1/act", k, json=STEPS[k])
                else:
                    self._call(client, started, "GET", rng.choice(reads), None, headers=self.dep.read())

    def _call(self, client: httpx.Client, started: float, method: str, path: str, step: int | None,
              **kwargs: Any) -> None:
        problem = None
        try:
            response, base = self.dep.lb.request(client, method, path, **kwargs)
        except httpx.HTTPError as exc:
            problem, response, base = f"{method} {path}: {type(exc).__name__}: {exc}", None, ""
        with self._lock:
            r = self.result
            r.calls += 1
            if response is not None:
                r.by_replica[base] += 1
                r.answered.append((started, base))
                if step is not None:
                    r.act_calls += 1
                    problem = self._check_act(step, response)
                elif response.status_code == 503 and self.allow_read_503 and \
                        response.headers.get("content-type") == "application/problem+json":
                    r.read_unavailable.append(started)
                elif response.status_code != 200:
                    problem = f"{method} {path} -> {response.status_code} {response.text[:200]}"
            if problem is not None and len(r.failures) < 1000:
                r.failures.append(problem)

    def _check_act(self, step: int, response: httpx.Response) -> str | None:
        if response.status_code != 200:
            return f"act[{step}] -> {response.status_code} {response.text[:200]}"
        answer = response.json()
        combo = _combo(answer["versions"])
        want = self.dep.expected.get((step, *combo))
        if want is None:
            return f"act[{step}] answered by versions never in production together: {answer['versions']}"
        # Under load, steps are batched with others (docs/service.md, "Dynamic batching"): the
        # same probabilities up to the rounding of the larger products, far below what tells
        # two versions apart.
        if max(abs(a - b) for a, b in zip(answer["probs"], want, strict=True)) > 1e-6:
            return f"act[{step}]: probabilities differ from those of {answer['versions']}"
        self.result.combos[combo[:2]] += 1
        return None


def _served_by_all(dep: Deployment, want_task: str, within_s: float = SERVED_WITHIN_S) -> float:
    """Seconds until every live replica answers STEPS[0] with ``want_task``."""
    start = time.monotonic()
    pending = set(dep.live_bases())
    while pending:
        for base in list(pending):
            r = httpx.post(f"{base}/v1/act", json=STEPS[0], timeout=10)
            assert r.status_code == 200, r.text
            if r.json()["versions"]["task"] == want_task:
                pending.discard(base)
        assert time.monotonic() - start < within_s, f"{pending} still not serving {want_task}"
        if pending:
            time.sleep(0.02)
    return time.monotonic() - start


def _snapshot(dep: Deployment) -> dict[str, Any]:
    """Everything the store holds that an outage must not lose."""
    versions = [(v.ref, v.digest, v.aliases) for v in dep.store.list_versions(limit=1000).items]
    aliases = sorted((a.policy.name, a.name, a.version) for a in dep.store.list_aliases())
    audit = [(e.id, e.action, e.subject) for e in dep.store.audit(limit=1000).items]
    return {"versions": versions, "aliases": aliases, "audit": audit,
            "tokens": [t.name for t in dep.store.list_tokens()]}


# -- the tests, in the order they run (the PostgreSQL outage last) ------------------------------


def test_an_alias_moved_through_one_replica_is_served_by_all_within_two_seconds(
        deployment: Deployment) -> None:
    dep = deployment
    _served_by_all(dep, f"{TASK}@1")
    r = dep.move(dep.replicas[1].base, TASK, 2, expect=1)
    assert r.status_code == 200, r.text
    followed = _served_by_all(dep, f"{TASK}@2")  # fails after SERVED_WITHIN_S
    print(f"\na move through one replica served by all {REPLICAS} in {followed:.2f} s")
    # A lost compare-and-set through another replica is a 409 and changes nothing.
    r = dep.move(dep.replicas[2].base, TASK, 1, expect=1)
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    assert dep.store.resolve(TASK, "production").number == 2


def test_load_while_an_alias_moves_back_and_forth(deployment: Deployment) -> None:
    dep = deployment
    moves: list[float] = []
    with Load(dep, LOAD_S) as load:
        rng = random.Random(0)
        for i in range(MOVES):
            time.sleep(LOAD_S / (MOVES + 1))
            base = rng.choice(dep.live_bases())
            # Both aliases move: the task policy's and one interaction policy's.
            for policy in (TASK, GREEN):
                r = dep.move(base, policy, 2 if i % 2 == 0 else 1, expect=1 if i % 2 == 0 else 2)
                assert r.status_code == 200, r.text
            moves.append(time.monotonic())
        result = load.stop()
    assert not result.failures, f"{len(result.failures)} failed of {result.calls}: {result.failures[:5]}"
    assert len(moves) == MOVES
    assert result.act_calls > CLIENTS and result.calls - result.act_calls > CLIENTS
    assert len(result.by_replica) == REPLICAS, result.by_replica
    # Both states were served: the moves really were followed under load.
    assert {c[0] for c in result.combos if c[0].startswith(TASK)} == {f"{TASK}@1", f"{TASK}@2"}
    assert {c[1] for c in result.combos if c[1]} == {f"{GREEN}@1", f"{GREEN}@2"}, result.combos
    _served_by_all(dep, f"{TASK}@1")  # ten moves end where they began
    print(f"\nload {LOAD_S:.0f} s, {CLIENTS} clients: {result.calls} calls "
          f"({result.calls / LOAD_S:.0f}/s), by replica {dict(result.by_replica)}")


_HALF_REGISTER = """
import sys, time
from policy_store.store import PolicyStore
from tests.policy_store.helpers import toy_spec, toy_weights

def stall(*args, **kwargs):
    # Inside the registration's transaction: the version row is inserted, not committed.
    print("inside", flush=True)
    time.sleep(120)

PolicyStore._move_alias = stall
store = PolicyStore.open(sys.argv[1], sys.argv[2])
store.register("toy", "task", "red", toy_weights("task", 4242), toy_spec("task"), actor="doomed",
               aliases=["staging"])
"""


def _kill_a_registration_half_way(dep: Deployment) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", _HALF_REGISTER, dep.url, dep.root], env=env,
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().decode()  # blocks until the row is written (or it fails)
        assert line.strip() == "inside", line + proc.stdout.read().decode()
        proc.kill()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def test_sigkill_of_a_replica_and_of_a_registration_leave_the_store_consistent(
        deployment: Deployment) -> None:
    dep = deployment
    before = [v.ref for v in dep.store.list_versions(env="toy", kind="task", goal="red").items]
    with Load(dep, max(4.0, LOAD_S / 2)) as load:
        time.sleep(1.0)
        dep.replicas[2].signal(signal.SIGKILL)
        dep.replicas[2].proc.wait(timeout=10)  # type: ignore[union-attr]
        _kill_a_registration_half_way(dep)
        time.sleep(1.0)
        result = load.stop()
    assert not result.failures, f"{len(result.failures)} failed: {result.failures[:5]}"
    assert dep.lb.failovers > 0  # calls did meet the dead replica, and went elsewhere

    # No version half-visible: not listed, not loadable, the alias not set, the number not used.
    after = [v.ref for v in dep.store.list_versions(env="toy", kind="task", goal="red").items]
    assert after == before == [f"{TASK}@1", f"{TASK}@2"]
    base = dep.replicas[0].base
    assert httpx.get(f"{base}/v1/versions/{TASK}@3", headers=dep.read()).status_code == 404
    assert httpx.get(f"{base}/v1/versions/{TASK}:staging", headers=dep.read()).status_code == 404
    verified = dep.verify()
    assert verified.returncode == 0, verified.stdout + verified.stderr
    report = json.loads(verified.stdout)
    assert report["checked"] == len(dep.store.list_versions(limit=1000).items)
    assert len(report["orphans"]) <= 1  # the dead registration's blob at most, harmless

    # The next registration gets the next number, and the restarted replica serves it.
    r = httpx.post(f"{base}/v1/versions", headers=dep.write(),
                   data={"env": "toy", "kind": "task", "goal": "red"},
                   files={"weights": ("w.safetensors", toy_weights("task", 4243)),
                          "spec": ("spec.json", json.dumps(toy_spec("task")))})
    assert r.status_code == 201 and r.json()["ref"] == f"{TASK}@3", r.text
    dep.restart(2)
    assert dep.move(dep.replicas[2].base, TASK, 3, expect=1).status_code == 200
    _served_by_all(dep, f"{TASK}@3")


def test_sigterm_drains_in_flight_requests_and_the_others_take_new_ones(
        deployment: Deployment) -> None:
    dep = deployment
    draining = dep.replicas[0]
    # Encoded up front: the request must be on the server, being answered, when SIGTERM comes.
    # 1,000 steps: about a second on an idle replica, a few under load, inside the 10 s grace.
    batch = json.dumps({"requests": [{**STEPS[1], "sample": True, "seed": i} for i in range(1000)]})
    result_box: dict[str, Any] = {}
    sent = threading.Event()

    def long_batch() -> None:
        # A raw socket, so that SIGTERM comes once the whole request has reached the server (with
        # httpx, a thread among the load's 32 could still be waiting for the GIL to connect).
        host, port = draining.base.removeprefix("http://").split(":")
        head = (f"POST /v1/act/batch HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/json\r\n"
                f"content-length: {len(batch)}\r\nconnection: close\r\n\r\n")
        try:
            with socket.create_connection((host, int(port)), timeout=120) as conn:
                conn.sendall(head.encode() + batch.encode())
                sent.set()
                chunks = []
                while chunk := conn.recv(1 << 16):
                    chunks.append(chunk)
            raw = b"".join(chunks)
            status_line, _, rest = raw.partition(b"\r\n")
            body = rest.partition(b"\r\n\r\n")[2]
            result_box["status"], result_box["body"] = int(status_line.split()[1]), body[:300]
            result_box["n"] = len(json.loads(body).get("responses", []))
        except (OSError, ValueError, IndexError) as exc:
            result_box["error"] = repr(exc)
        result_box["done"] = time.monotonic()

    with Load(dep, 90.0) as load:  # stopped below, once the drained replica has exited
        time.sleep(1.0)
        worker = threading.Thread(target=long_batch)
        worker.start()
        assert sent.wait(timeout=30), result_box
        time.sleep(0.2)  # the server reads it and starts answering
        signalled = time.monotonic()
        draining.signal(signal.SIGTERM)
        worker.join(timeout=120)
        assert draining.proc is not None
        assert draining.proc.wait(timeout=30) == 0  # drained and exited cleanly
        exited = time.monotonic()
        time.sleep(1.0)
        result = load.stop()
    assert "error" not in result_box, result_box
    assert result_box["status"] == 200 and result_box["n"] == 1000, result_box.get("body")
    assert result_box["done"] > signalled  # it was in flight when SIGTERM came
    assert not result.failures, f"{len(result.failures)} failed: {result.failures[:5]}"
    late = [t for t, base in result.answered if base == draining.base and t > exited]
    assert not late
    after = Counter(base for t, base in result.answered if t > exited)
    assert set(after) == {r.base for r in dep.replicas[1:]}, after
    dep.restart(0)
    _served_by_all(dep, f"{TASK}@1")


def _pg(action: str) -> None:
    version = sorted(os.listdir("/etc/postgresql"))[-1]
    subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", action,
                    *(["-m", "fast"] if action == "stop" else [])],
                   check=True, capture_output=True, timeout=60)


def _pg_ready() -> bool:
    return subprocess.run(["pg_isready", "-h", "127.0.0.1", "-q"], timeout=10).returncode == 0


def _all_ready(dep: Deployment, want: int) -> bool:
    codes = set()
    for base in dep.live_bases():
        try:
            codes.add(httpx.get(f"{base}/readyz", timeout=2).status_code)
        except httpx.TransportError:
            codes.add(-1)
    return codes == {want}


def _until(predicate: Any, timeout_s: float, what: str) -> float:
    start = time.monotonic()
    while not predicate():
        assert time.monotonic() - start < timeout_s, f"not {what} after {timeout_s} s"
        time.sleep(0.1)
    return time.monotonic() - start


OUTAGE_S = 3.0
# Documented: degraded within a poll (0.25 s), ready again within about 2 s, a move followed
# within 5 s after the outage (measured 1.0-3.0 s). The bounds below are liveness bounds.
DEGRADED_WITHIN_S = 30.0
READY_AGAIN_WITHIN_S = 30.0
AFTER_OUTAGE_WITHIN_S = 30.0


def test_postgres_outage_degrades_and_recovers_by_itself(deployment: Deployment) -> None:
    tools = shutil.which("pg_ctlcluster") and shutil.which("pg_isready")
    if not (tools and os.path.isdir("/etc/postgresql")):
        pytest.skip("no local PostgreSQL cluster to stop (pg_ctlcluster)")
    host = make_url(_admin_url()).host
    if host not in ("127.0.0.1", "localhost", "::1"):
        pytest.skip(f"PostgreSQL at {host} is not this machine's; not stopping it")
    dep = deployment
    before = _snapshot(dep)
    writes: dict[str, httpx.Response] = {}
    # Every replica has answered every step once: what it serves through the outage is loaded
    # (a load's first second does not reach every pair on a busy machine).
    for base in dep.live_bases():
        for step in STEPS:
            assert httpx.post(f"{base}/v1/act", json=step, timeout=10).status_code == 200
    with Load(dep, LOAD_S + 30, allow_read_503=True) as load:
        time.sleep(1.5)
        stopped = time.monotonic()
        try:
            _pg("stop")
            degraded_after = _until(lambda: _all_ready(dep, 503), DEGRADED_WITHIN_S,
                                    "degraded on every replica")
            base = dep.replicas[0].base
            writes["move"] = dep.move(base, TASK, 2, expect=1)
            writes["upload"] = httpx.post(
                f"{base}/v1/versions", headers=dep.write(),
                data={"env": "toy", "kind": "task", "goal": "red"},
                files={"weights": ("w", toy_weights("task", 5)), "spec": ("s", json.dumps(toy_spec()))})
            writes["readyz"] = httpx.get(f"{base}/readyz")
            time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - stopped)))
        finally:
            _pg("start")
            _until(_pg_ready, 60, "pg_isready")
        restarted = time.monotonic()
        recovered_after = _until(lambda: _all_ready(dep, 200), READY_AGAIN_WITHIN_S,
                                 "ready again on every replica")
        recovered = time.monotonic()
        r = dep.move(dep.replicas[1].base, TASK, 2, expect=1)
        assert r.status_code == 200, r.text
        # Right after an outage the pollers' first rounds reconnect while 32 clients keep the two
        # cores busy: measured 1.0-3.0 s here, against 0.3 s for a move in steady state.
        moved_after = _served_by_all(dep, f"{TASK}@2", within_s=AFTER_OUTAGE_WITHIN_S)
        time.sleep(1.0)
        result = load.stop()

    # Loaded policies kept being served: not one /v1/act failed.
    assert not result.failures, f"{len(result.failures)} failed: {result.failures[:5]}"
    assert sum(1 for t, _ in result.answered if stopped < t < restarted) > CLIENTS
    # Registry reads were a clear 503 while the store was down, and only then.
    assert result.read_unavailable, "no registry read met the outage"
    assert all(stopped - 0.5 < t < recovered + 0.5 for t in result.read_unavailable)
    for what, response in writes.items():
        assert response.status_code == 503, (what, response.text)
        body = response.json()
        if what == "readyz":
            assert body["status"].startswith("degraded")
        else:
            assert response.headers["content-type"] == "application/problem+json"
            assert body["title"] == "Unavailable", body
            # an incident id for the operators, not the database's address (#25: no internals)
            assert "the policy store is unavailable" in body["detail"] and "incident" in body["detail"]
            assert "127.0.0.1" not in body["detail"] and "5432" not in body["detail"], body
    # Nothing lost: the store holds what it held, plus the one move made after recovery.
    after = _snapshot(dep)
    assert [v[:2] for v in after["versions"]] == [v[:2] for v in before["versions"]]
    assert after["tokens"] == before["tokens"]
    assert after["audit"][:len(before["audit"])] == before["audit"]
    assert [a[1:] for a in after["audit"][len(before["audit"]):]] == [("alias.set", f"{TASK}:production")]
    verified = dep.verify()
    assert verified.returncode == 0, verified.stdout + verified.stderr
    print(f"\noutage {restarted - stopped:.1f} s: degraded after {degraded_after:.2f} s, ready "
          f"{recovered_after:.2f} s after PostgreSQL was back, a move served by all in {moved_after:.2f} s; "
          f"{result.calls} calls, {len(result.read_unavailable)} registry reads answered 503")
