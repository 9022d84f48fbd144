"""`coexist serve` as a real process on loopback: answers, follows alias moves, drains on SIGTERM."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from policy_store.store import PolicyStore
from service.client import GrpcClient, RestClient, ServiceCallError
from service.process import free_port, spawn_serve, wait_ready
from service.schema import ActRequest, OtherAgent
from tests.service.helpers import populate

# Liveness bounds, not speed claims (those are `make bench`'s): each is far above what this
# machine measures, so that two cores busy with training do not fail them.
MOVE_LANDS_WITHIN_S = 30.0  # documented: within 2 s (polled every 0.2 s here; measured ~0.2 s)


def _obs(seed: int) -> list[float]:
    return np.random.default_rng(seed).uniform(0, 1, 18).tolist()


def _toy_store(tmp_path: Path) -> tuple[str, str]:
    """(database URL, artifact root) of a populated toy store under ``tmp_path``."""
    url, root = f"sqlite:///{tmp_path / 'toy.sqlite'}", str(tmp_path / "art")
    store = PolicyStore.open(url, root, check_schema=False)
    store.upgrade()
    populate(store)
    store.close()
    return url, root


def _request(**changes: object) -> ActRequest:
    base: dict[str, object] = dict(env="toy", goal="red", observation=_obs(0), sample=False,
                                   others=(OtherAgent("a", _obs(1), goal="blue"),))
    base.update(changes)
    return ActRequest(**base)  # type: ignore[arg-type]


def test_serves_follows_an_alias_and_drains_on_sigterm(
    serve_process: tuple[subprocess.Popen[bytes], str, int, PolicyStore]
) -> None:
    proc, base, grpc_port, store = serve_process
    with GrpcClient(f"127.0.0.1:{grpc_port}") as grpc_client:
        over_grpc = grpc_client.act_request(_request())
    with RestClient(base) as client:
        first = client.act_request(_request())
        assert over_grpc.probs == pytest.approx(first.probs, abs=1e-6)  # one core, two adapters
        assert first.versions["task"] == "toy/task/red@1"
        assert sum(first.probs) == pytest.approx(1.0)
        with pytest.raises(ServiceCallError) as err:
            client.act_request(_request(goal="mauve"))
        assert err.value.status == 422 and err.value.field == "goal"

        store.set_alias("toy/task/red", "production", 2, actor="op")
        moved = time.monotonic()
        while client.act_request(_request()).versions["task"] != "toy/task/red@2":
            assert time.monotonic() - moved < MOVE_LANDS_WITHIN_S, (
                f"the alias move was not served after {MOVE_LANDS_WITHIN_S:.0f} s")
            time.sleep(0.02)

        # A long batch is in flight when SIGTERM arrives: it completes; the process exits 0.
        result: dict[str, object] = {}

        def long_batch() -> None:
            try:
                result["answers"] = client.act_batch([_request(seed=i, sample=True)
                                                      for i in range(3000)])
            except Exception as exc:
                result["error"] = exc
            result["done"] = time.monotonic()

        worker = threading.Thread(target=long_batch)
        worker.start()
        deadline = time.monotonic() + 30
        while "coexist_requests_in_flight 1.0" not in httpx.get(f"{base}/metrics").text:
            assert time.monotonic() < deadline and worker.is_alive(), "the batch never got in flight"
            time.sleep(0.005)
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        worker.join(timeout=30)
        assert "error" not in result, result.get("error")
        assert len(result["answers"]) == 3000  # type: ignore[arg-type]
        assert result["done"] > signalled  # it really was in flight when the signal came
    assert proc.wait(timeout=30) == 0
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{base}/healthz", timeout=1)


def test_a_drain_delay_keeps_answering_while_readiness_says_503(tmp_path: Path) -> None:
    url, root = _toy_store(tmp_path)
    port = free_port()
    # Readiness turns 503 at SIGTERM and the process answers on for the whole drain delay: the
    # delay is long enough that a busy machine still sees 503 and then an answer inside it
    # (measured: readiness 503 and the step answered within 0.1 s of the signal).
    proc = spawn_serve(port, env={"COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": root},
                       extra=["--drain-delay", "5"])
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        proc.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        while httpx.get(f"{base}/readyz").status_code == 200:
            assert time.monotonic() - signalled < 4.0, "readiness did not turn 503 in the drain delay"
            time.sleep(0.02)
        assert httpx.get(f"{base}/healthz").status_code == 503  # what HAProxy checks
        # Taken out of the load balancer's pool, but still answering whoever is already on it.
        with RestClient(base) as client:
            assert client.act_request(_request()).versions["task"] == "toy/task/red@1"
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_streams_open_at_shutdown_end_with_unavailable_and_no_traceback(tmp_path: Path) -> None:
    """A stream may go on stepping while the server drains; one still open as the grace ends is
    closed between two steps with UNAVAILABLE, and the log holds no ERROR and no traceback."""
    url, root = _toy_store(tmp_path)
    port, grpc_port = free_port(), free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = spawn_serve(port, grpc_port, env={"COEXIST_DATABASE_URL": url,
                                                 "COEXIST_ARTIFACT_ROOT": root},
                           extra=["--grace", "5"], stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)
        stepping: list[float] = []
        errors: list[BaseException] = []
        signalled = threading.Event()

        def episode() -> None:
            with GrpcClient(f"127.0.0.1:{grpc_port}", timeout=30) as client:
                try:
                    with client.stream("toy", "red", sample=False) as ep:
                        deadline = time.monotonic() + 20  # bounded: the server ends it long before
                        while time.monotonic() < deadline:
                            ep.step(_obs(len(stepping)))
                            if signalled.is_set():
                                stepping.append(time.monotonic())
                            time.sleep(0.05)
                except Exception as exc:  # the stream's end, as the client sees it
                    errors.append(exc)

        thread = threading.Thread(target=episode)
        thread.start()
        time.sleep(0.5)
        signalled.set()
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        thread.join(timeout=30)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(errors) == 1 and "shutting down" in str(errors[0]), errors
    assert "UNAVAILABLE" in str(errors[0])
    # It kept stepping through the drain: steps answered at least half-way into the 5 s grace
    # (streams are closed at 4.5 s; a stream cut at SIGTERM would stop at once). Two seconds of
    # slack against a step every ~0.06 s here, so a busy machine still makes it.
    assert stepping and stepping[-1] - sent > 2.5, (len(stepping), stepping[-1:] and stepping[-1] - sent)
    text = log.read_text()
    assert "Traceback" not in text and "ERROR" not in text, text


def test_slow_clients_are_shed_beyond_the_cap_and_timed_out_within_it(tmp_path: Path) -> None:
    """The real uvicorn with a cap of 16 connections and a 1 s body timeout: 24 clients trickling
    a body hold at most 16 connections; those beyond get 503 at once, those within 408 after the
    timeout, and health answers again once they are gone (the ASGI-level tests cannot show this)."""
    from tests.faults import slow_client

    url, root = _toy_store(tmp_path)
    port = free_port()
    proc = spawn_serve(port, env={"COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": root,
                                  "COEXIST_MAX_CONNECTIONS": "16", "COEXIST_BODY_READ_S": "1"})
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)

        async def flood() -> list[tuple[int | str, float]]:
            clients = []
            for _ in range(24):  # one by one: the cap counts the connections open at each request
                clients.append(asyncio.create_task(slow_client(port, "/v1/act", 10_000, 30.0)))
                await asyncio.sleep(0.02)
            return list(await asyncio.gather(*clients))

        results = asyncio.run(flood())
        assert httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5).status_code == 200
        assert proc.poll() is None
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
    statuses = [s for s, _ in results]
    assert set(statuses) <= {408, 503}, statuses
    assert 8 <= statuses.count(408) <= 16 and statuses.count(503) >= 8, statuses
    # The 408s waited out the 1 s body timeout (measured 1.0 s) and none was held until the
    # client gave up (30 s); the 503s came at once (measured under 0.01 s), not after a body
    # timeout's worth of waiting.
    assert all(0.9 <= t < 15 for s, t in results if s == 408), results
    assert all(t < 0.9 for s, t in results if s == 503), results
