"""`coexist serve --workers N`: N processes on the same ports under a supervisor, as real processes
on loopback — both answer, each follows an alias move, a killed one is restarted, SIGTERM drains
them all."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from policy_store.store import PolicyStore
from service.client import GrpcClient
from service.process import REPO, free_port, spawn_serve
from service.schema import ActRequest, OtherAgent
from service.serve import reuse_port_socket
from tests.service.helpers import populate

# Liveness bounds, not speed claims: far above what this machine measures (the line ~15 s after
# the start, most of it the supervisor's imports; a killed worker serving again ~2.3 s after
# the kill), so that a core busy with training does not fail them.
START_WITHIN_S = 120.0
MOVE_LANDS_WITHIN_S = 30.0
RESTART_WITHIN_S = 60.0
CONNECTIONS = 200  # fresh connections to find both workers: each lands on one at random


def _obs(seed: int) -> list[float]:
    return np.random.default_rng(seed).uniform(0, 1, 18).tolist()


def _step(**changes: Any) -> dict[str, Any]:
    body = {"env": "toy", "goal": "red", "observation": _obs(0), "sample": False,
            "others": [{"id": "a", "observation": _obs(1), "goal": "blue"}]}
    return {**body, **changes}


def _worker_info(base: str) -> tuple[int, int, str]:
    """(worker, pid, the metrics text) of whichever worker a fresh connection reaches."""
    text = httpx.get(f"{base}/metrics", timeout=10).text
    line = next(li for li in text.splitlines() if li.startswith("coexist_worker_info{"))
    labels = dict(re.findall(r'(\w+)="([^"]*)"', line))
    assert labels["workers"] == "2"
    return int(labels["worker"]), int(labels["pid"]), text


def _in_flight(text: str) -> float:
    match = re.search(r"^coexist_requests_in_flight (\S+)$", text, re.MULTILINE)
    assert match, text
    return float(match.group(1))


class _Lines:
    """The supervisor's stdout, read by a thread (a bounded wait never blocks on a pipe)."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.lines: list[str] = []
        assert proc.stdout is not None
        stdout = proc.stdout
        self.thread = threading.Thread(target=lambda: self.lines.extend(
            line.decode() for line in iter(stdout.readline, b"")), daemon=True)
        self.thread.start()

    def serving(self) -> list[str]:
        return [line for line in self.lines if line.startswith("coexist serving REST on ")]


@pytest.fixture
def two_workers(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], _Lines, int, PolicyStore,
                                                   set[int]]]:
    """A supervisor with two workers on REST port 0 (it picks the port): (process, its stdout,
    gRPC port, store, the worker pids seen — each killed at the end if still alive)."""
    url, root = f"sqlite:///{tmp_path / 'w.sqlite'}", str(tmp_path / "art")
    store = PolicyStore.open(url, root, check_schema=False)
    store.upgrade()
    populate(store)
    grpc_port = free_port()
    env = {"COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": root, "COEXIST_WORKERS": "2",
           "COEXIST_RELOAD_INTERVAL_S": "0.2", "COEXIST_MAX_BATCH": "4000"}
    proc = spawn_serve(0, grpc_port, env=env, extra=["--grace", "5"], stdout=subprocess.PIPE)
    pids: set[int] = set()
    try:
        yield proc, _Lines(proc), grpc_port, store, pids
    finally:
        if proc.poll() is None:
            proc.kill()  # the workers drain when their supervisor is gone (its lifeline closes) ...
        proc.wait(timeout=10)
        for pid in pids:  # ... and are killed here if one did not (a fork: the same command)
            try:
                if b"service.cli" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, FileNotFoundError):
                pass
        store.close()


def test_two_workers_answer_follow_a_move_restart_and_drain(
        two_workers: tuple[subprocess.Popen[bytes], _Lines, int, PolicyStore, set[int]]) -> None:
    proc, out, grpc_port, store, pids = two_workers
    deadline = time.monotonic() + START_WITHIN_S
    while not out.serving():
        assert proc.poll() is None, f"the supervisor exited with {proc.returncode}"
        assert time.monotonic() < deadline, "no worker count line"
        time.sleep(0.1)
    line = out.serving()[0]
    assert line.rstrip().endswith(", 2 workers"), line
    assert f"gRPC on 127.0.0.1:{grpc_port}" in line
    port = int(re.search(r"http://127\.0\.0\.1:(\d+) ", line).group(1))  # type: ignore[union-attr]
    assert port != 0
    base = f"http://127.0.0.1:{port}"

    # Both workers answer on the one port, each its own process.
    workers: dict[int, int] = {}
    for _ in range(CONNECTIONS):
        worker, pid, _text = _worker_info(base)
        workers[worker] = pid
        if len(workers) == 2:
            break
    pids.update(workers.values())
    assert sorted(workers) == [1, 2] and len(set(workers.values())) == 2, workers
    assert proc.pid not in workers.values()
    for _ in range(4):  # gRPC on the shared port too, each channel a new connection
        with GrpcClient(f"127.0.0.1:{grpc_port}") as client:
            assert client.act_request(ActRequest(
                env="toy", goal="red", observation=_obs(0), sample=False,
                others=(OtherAgent("a", _obs(1), goal="blue"),))).versions["task"] == "toy/task/red@1"

    # An alias move: every worker's engine polls the store and serves the new version.
    store.set_alias("toy/task/red", "production", 2, actor="op")
    moved = time.monotonic()
    served: dict[str, str] = {}
    while set(served.values()) != {"toy/task/red@2"} or len(served) < 2:
        assert time.monotonic() - moved < MOVE_LANDS_WITHIN_S, f"not every worker followed: {served}"
        answer = httpx.post(f"{base}/v1/act", json=_step(), timeout=10)
        assert answer.status_code == 200, answer.text
        served[answer.headers["x-coexist-worker"]] = answer.json()["versions"]["task"]

    # A worker killed is restarted (a new pid for the same worker number) and answers again.
    os.kill(workers[1], signal.SIGKILL)
    killed = time.monotonic()
    while True:
        assert time.monotonic() - killed < RESTART_WITHIN_S, "worker 1 was not restarted"
        try:
            worker, pid, _text = _worker_info(base)
        except httpx.TransportError:  # a connection queued on the killed worker is reset
            continue
        pids.add(pid)
        if worker == 1 and pid != workers[1]:
            break
        time.sleep(0.05)
    workers[1] = pid
    for _ in range(CONNECTIONS):
        answer = httpx.post(f"{base}/v1/act", json=_step(), timeout=10)
        if answer.headers["x-coexist-worker"] == "1":
            assert answer.json()["versions"]["task"] == "toy/task/red@2"  # it started on the moved alias
            break
    else:
        pytest.fail("the restarted worker answered no step")

    # SIGTERM to the supervisor with a long batch in flight on each worker: both complete, every
    # worker drains and the supervisor exits 0.
    clients: dict[str, httpx.Client] = {}
    try:
        for _ in range(CONNECTIONS):  # one keep-alive connection to each worker
            client = httpx.Client(base_url=base, timeout=60)
            worker_name = client.get("/healthz").headers["x-coexist-worker"]
            if worker_name in clients:
                client.close()
            else:
                clients[worker_name] = client
            if len(clients) == 2:
                break
        assert sorted(clients) == ["1", "2"]
        # Each worker's thread posts the long batch again and again until the signal, so a worker
        # that finishes before the other is seen busy is soon busy again (the kernel picks which
        # worker a probe's fresh connection reaches, so seeing both can take a while). A worker
        # counts as busy only when a probe sees it in flight during the batch its thread is in now.
        body = json.dumps({"requests": [_step(seed=i, sample=True) for i in range(3000)]}).encode()
        stop = threading.Event()
        results: dict[str, Any] = {}
        posting: dict[str, int] = {}  # worker -> the number of the batch in flight from its thread

        def long_batches(name: str) -> None:
            try:
                for number in itertools.count():
                    posting[name] = number
                    reply = clients[name].post("/v1/act/batch", content=body,
                                               headers={"content-type": "application/json"})
                    posting.pop(name)
                    results[name] = (reply, time.monotonic())
                    if stop.is_set():
                        return
            except Exception as exc:
                posting.pop(name, None)
                results[name] = exc

        threads = [threading.Thread(target=long_batches, args=(name,)) for name in clients]
        for thread in threads:
            thread.start()
        seen: dict[str, int] = {}  # worker -> the batch number a probe saw it busy with
        deadline = time.monotonic() + 60
        while not all(posting.get(name, -1) == seen.get(name) for name in clients):
            assert time.monotonic() < deadline and all(t.is_alive() for t in threads), (
                f"the batches were never in flight on both workers together: {seen}, {results}")
            before = dict(posting)
            worker, _pid, text = _worker_info(base)
            name = str(worker)
            if _in_flight(text) >= 1 and name in before and posting.get(name) == before[name]:
                seen[name] = before[name]
        signalled = time.monotonic()
        stop.set()
        proc.send_signal(signal.SIGTERM)
        for thread in threads:
            thread.join(timeout=60)
    finally:
        for client in clients.values():
            client.close()
    for name in ("1", "2"):
        assert isinstance(results[name], tuple), results[name]
        reply, done = results[name]
        assert (reply.status_code, len(reply.json()["responses"]),
                reply.headers["x-coexist-worker"]) == (200, 3000, name)
        assert done > signalled  # it really was in flight when the signal came
    assert proc.wait(timeout=60) == 0
    out.thread.join(timeout=10)
    assert len(out.serving()) == 1, out.lines  # once, not again after the restart
    for pid in pids:  # the supervisor waited for its workers: none is left
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{base}/healthz", timeout=1)


def test_a_workers_connections_get_tcp_nodelay() -> None:
    """The workers' REST socket names IPPROTO_TCP, so asyncio sets TCP_NODELAY on what it accepts
    (without it every small answer waited ~40 ms for the client's delayed ACK: measured)."""

    async def accept_one() -> int:
        sock = reuse_port_socket("127.0.0.1", 0)
        accepted: asyncio.Future[int] = asyncio.get_running_loop().create_future()

        class Probe(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                accepted.set_result(transport.get_extra_info("socket").getsockopt(
                    socket.IPPROTO_TCP, socket.TCP_NODELAY))

        server = await asyncio.get_running_loop().create_server(Probe, sock=sock)
        try:
            _reader, writer = await asyncio.open_connection(*sock.getsockname()[:2])
            value = await asyncio.wait_for(accepted, 10)
            writer.close()
            return value
        finally:
            server.close()

    assert asyncio.run(accept_one()) != 0


@pytest.mark.parametrize(("args", "env"), [(["--workers", "0"], {}), (["--workers", "-2"], {}),
                                           ([], {"COEXIST_WORKERS": "0"})])
def test_fewer_than_one_worker_is_a_usage_error(args: list[str], env: dict[str, str]) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--rest-port", "0", "--grpc-port", "0", *args],
        env={**os.environ, **env, "PYTHONPATH": str(REPO)}, cwd=REPO, capture_output=True, text=True,
        timeout=120)
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    message = " ".join(re.sub("[│╭╮╰╯─]", " ", result.stderr).split())  # out of its box
    assert "Invalid value for '--workers'" in message, message
    assert "greater than or equal to 1" in message, message
    assert "coexist serving" not in result.stdout
