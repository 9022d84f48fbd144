"""Faults against a real `coexist serve` on loopback: what its users see while the database goes
away or hangs, and while slow clients hold connections up to the cap.

1. **Outage** — PostgreSQL behind a TCP proxy (tests/faults.py) that is cut for
   ``COEXIST_BENCH_OUTAGE_S`` (20) seconds, with infer tokens required. Four REST threads
   (`/v1/act`, keep-alive) and two gRPC threads (`Act`) step with one known token; a probe reads
   `/healthz` every 50 ms. Counted per phase (before, during, after): requests and failures
   (anything but 200/OK). During the outage, a token never seen before and a step needing a
   policy not yet loaded are each tried once.
2. **Hang** — the same, with the proxy holding every byte instead (connections stay open, nothing
   answers): the database that hangs. The figure that matters is `/healthz` latency.
3. **Slow clients** — a server over SQLite with the shipped caps (`COEXIST_MAX_CONNECTIONS` 1024,
   `COEXIST_BODY_READ_S` 10). ``cap + 100`` clients each send the headers of a `/v1/act` with a
   100 kB body, then one byte every 0.5 s. Counted: connections held, connections shed (503) and
   how fast, the 408s at the body timeout, the server's open files at the peak, what `/healthz`
   answered meanwhile, and how long until it answers 200 again.

Clients, probe, proxy and server share the machine's 2 cores. PostgreSQL comes from
``COEXIST_BENCH_POSTGRES_URL`` (else ``COEXIST_TEST_POSTGRES_URL``, else the local `test`
database); a database ``coexist_bench_faults`` is made for the run and dropped after.

Run: ``.venv/bin/python -m benchmarks.run faults``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from benchmarks.common import percentiles, write_result
from service.process import free_port, spawn_serve, stop, wait_ready
from tests.faults import TcpProxy, slow_client

ENV_NAME = "particle"  # 35 goals: the steps need a few, the rest are not loaded
BEFORE_S, AFTER_S = 5.0, 8.0
OUTAGE_S = float(os.environ.get("COEXIST_BENCH_OUTAGE_S", "20"))
REST_THREADS, GRPC_THREADS = 4, 2
DATABASE = "coexist_bench_faults"
PG_URL = (os.environ.get("COEXIST_BENCH_POSTGRES_URL") or os.environ.get("COEXIST_TEST_POSTGRES_URL")
          or "postgresql+psycopg://postgres@127.0.0.1:5432/test")


# -- the database, the store and the server -----------------------------------------------------


@contextlib.contextmanager
def _database() -> Iterator[str]:
    """A fresh database for the run (dropped after); its URL."""
    url = make_url(PG_URL)
    admin = create_engine(url.set(database="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"DROP DATABASE IF EXISTS {DATABASE} WITH (FORCE)"))
        conn.execute(text(f"CREATE DATABASE {DATABASE}"))
    try:
        yield url.set(database=DATABASE).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP DATABASE IF EXISTS {DATABASE} WITH (FORCE)"))
        admin.dispose()


@contextlib.contextmanager
def _server(tmp: Path, name: str, database_url: str, **env: str) -> Iterator[tuple[int, int, int]]:
    """(REST port, gRPC port, pid) of a `coexist serve` on loopback."""
    rest, grpc_port = free_port(), free_port()
    child_env = {"COEXIST_DATABASE_URL": database_url, "COEXIST_ARTIFACT_ROOT": str(tmp / "artifacts"),
                 "COEXIST_TORCH_THREADS": "1", **env}
    with (tmp / f"{name}.log").open("wb") as log:
        proc = spawn_serve(rest, grpc_port, env=child_env, extra=["--grace", "5"], stdout=log,
                           stderr=subprocess.STDOUT)
    try:
        wait_ready(f"http://127.0.0.1:{rest}", proc, timeout=90)
        yield rest, grpc_port, proc.pid
    finally:
        stop(proc)


def _bodies() -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The step that is served from loaded policies, and steps for goals whose policies are not."""
    from benchmarks.fixtures import case_request
    from trainer import envs

    goals = envs.make(ENV_NAME).spec().goals
    req = case_request(ENV_NAME, 1, history=False, as_lists=True)
    loaded = {"env": req.env, "goal": req.goal, "observation": req.observation, "sample": False,
              "others": [{"id": o.id, "observation": o.observation, "goal": goals[0]} for o in req.others]}
    unloaded = [{"env": req.env, "goal": g, "observation": req.observation, "sample": False}
                for g in goals if g not in (req.goal, goals[0])]
    return loaded, unloaded


# -- load and probes ------------------------------------------------------------------------------


@dataclass
class _Samples:
    """(start time, latency s, ok) of every call, per kind; thread-safe by the GIL's list.append."""

    calls: dict[str, list[tuple[float, float, bool]]] = field(default_factory=dict)

    def add(self, kind: str, start: float, ok: bool) -> None:
        self.calls.setdefault(kind, []).append((start, time.monotonic() - start, ok))

    def phase(self, kind: str, t0: float, t1: float) -> dict[str, Any]:
        inside = [(lat, ok) for start, lat, ok in self.calls.get(kind, []) if t0 <= start < t1]
        out: dict[str, Any] = {"requests": len(inside), "failed": sum(1 for _, ok in inside if not ok)}
        if inside:
            out.update({k: round(v, 2) for k, v in percentiles([lat for lat, _ in inside]).items()})
            out["max_ms"] = round(1000 * max(lat for lat, _ in inside), 1)
        return out


def _rest_loop(base: str, body: bytes, token: str, samples: _Samples, until: threading.Event) -> None:
    headers = {"content-type": "application/json", "authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, timeout=30) as client:
        while not until.is_set():
            start = time.monotonic()
            try:
                ok = client.post("/v1/act", content=body, headers=headers).status_code == 200
            except httpx.HTTPError:
                ok = False
            samples.add("rest_act", start, ok)


def _grpc_loop(target: str, body: dict[str, Any], token: str, samples: _Samples,
               until: threading.Event) -> None:
    from service.grpc.client import GrpcClient
    from service.schema import OtherAgent

    others = [OtherAgent(o["id"], o["observation"], goal=o["goal"]) for o in body["others"]]
    with GrpcClient(target, token=token, timeout=30) as client:
        while not until.is_set():
            start = time.monotonic()
            try:
                client.act(body["env"], body["goal"], body["observation"], others, sample=False)
                ok = True
            except Exception:
                ok = False
            samples.add("grpc_act", start, ok)


def _healthz(port: int) -> bool:
    """One `GET /healthz` on a new connection, as a load balancer's check (raw, so the figure is
    the server's and not an HTTP client's set-up)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nhost: 127.0.0.1\r\nconnection: close\r\n\r\n")
        return sock.recv(64).startswith(b"HTTP/1.1 200")


def _health_loop(port: int, samples: _Samples, until: threading.Event, every_s: float = 0.05) -> None:
    while not until.is_set():
        start = time.monotonic()
        try:
            ok = _healthz(port)
        except OSError:
            ok = False
        samples.add("healthz", start, ok)
        time.sleep(max(0.0, every_s - (time.monotonic() - start)))


def _once(base: str, body: dict[str, Any], token: str) -> dict[str, Any]:
    start = time.monotonic()
    try:
        response = httpx.post(f"{base}/v1/act", json=body, timeout=30,
                              headers={"authorization": f"Bearer {token}"})
        status: Any = response.status_code
    except httpx.HTTPError as exc:
        status = type(exc).__name__
    return {"status": status, "answered_in_s": round(time.monotonic() - start, 2)}


def _fault_run(rest: int, grpc_port: int, token: str, fault: Callable[[], None], restore: Callable[[], None],
               probes: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Load through ``BEFORE_S``, the fault for ``OUTAGE_S``, then ``AFTER_S``: the figures."""
    base = f"http://127.0.0.1:{rest}"
    loaded, _ = _bodies()
    body = orjson.dumps(loaded)
    samples, until = _Samples(), threading.Event()
    threads = [threading.Thread(target=_rest_loop, args=(base, body, token, samples, until))
               for _ in range(REST_THREADS)]
    threads += [threading.Thread(target=_grpc_loop, args=(f"127.0.0.1:{grpc_port}", loaded, token,
                                                          samples, until)) for _ in range(GRPC_THREADS)]
    threads.append(threading.Thread(target=_health_loop, args=(rest, samples, until)))
    _once(base, loaded, token)  # the policies of the loaded step are loaded before the clock
    t0 = time.monotonic()
    for t in threads:
        t.start()
    time.sleep(BEFORE_S)
    t_fault = time.monotonic()
    fault()
    time.sleep(OUTAGE_S / 2)
    probed: dict[str, Any] = {}
    prober = threading.Thread(target=lambda: probed.update(probes()))  # off the fault's clock
    prober.start()
    time.sleep(max(0.0, t_fault + OUTAGE_S - time.monotonic()))
    t_restore = time.monotonic()
    restore()
    time.sleep(AFTER_S)
    until.set()
    for t in threads:
        t.join(timeout=60)
    prober.join(timeout=60)
    t_end = time.monotonic()
    phases = {"before": (t0, t_fault), "during": (t_fault, t_restore), "after": (t_restore, t_end)}
    out: dict[str, Any] = {"fault_s": round(t_restore - t_fault, 1)}
    for kind in ("rest_act", "grpc_act", "healthz"):
        out[kind] = {name: samples.phase(kind, *span) for name, span in phases.items()}
    out["during_probes"] = probed
    return out


# -- slow clients up to the connection cap ------------------------------------------------------


def _open_files(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def _slow_clients(tmp: Path, cap: int, body_read_s: float) -> dict[str, Any]:
    url = f"sqlite:///{tmp / 'slow.sqlite'}"
    from benchmarks.fixtures import build_store

    build_store(tmp, ENV_NAME, url=url).close()
    extra = 100
    with _server(tmp, "slow-clients", url, COEXIST_MAX_CONNECTIONS=str(cap),
                 COEXIST_BODY_READ_S=str(body_read_s)) as (rest, _, pid):
        samples, until = _Samples(), threading.Event()
        prober = threading.Thread(target=_health_loop, args=(rest, samples, until, 0.1))
        stepper = threading.Thread(target=_rest_loop, args=(  # a robot on a keep-alive connection
            f"http://127.0.0.1:{rest}", orjson.dumps(_bodies()[0]), "none-needed", samples, until))
        fds: list[int] = []
        peak = threading.Event()

        def count_files() -> None:
            while not peak.is_set():
                fds.append(_open_files(pid))
                time.sleep(0.2)

        counter = threading.Thread(target=count_files)

        async def flood() -> list[tuple[int | str, float]]:
            tasks = []
            for i in range(cap + extra):
                tasks.append(asyncio.create_task(slow_client(rest, "/v1/act", 100_000, body_read_s + 10)))
                if i % 50 == 49:
                    await asyncio.sleep(0.05)  # about 2 s to open them all
            return list(await asyncio.gather(*tasks))

        t0 = time.monotonic()
        prober.start()
        stepper.start()
        counter.start()
        results = asyncio.run(flood())
        t_flood_end = time.monotonic()
        peak.set()
        counter.join()
        recovered_at = None
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # after the flood: until /healthz answers 200 again
            with contextlib.suppress(OSError):
                if _healthz(rest):
                    recovered_at = time.monotonic()
                    break
            time.sleep(0.1)
        until.set()
        prober.join(timeout=30)
        stepper.join(timeout=30)
    statuses: dict[str, int] = {}
    for status, _ in results:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    shed = [s for status, s in results if status == 503]
    timed_out = [s for status, s in results if status == 408]
    return {
        "cap": cap, "body_read_s": body_read_s, "clients": cap + extra, "answers": statuses,
        "held_until_the_body_timeout": len(timed_out),
        "time_to_408": percentiles(timed_out) if timed_out else None,
        "shed_503": len(shed), "time_to_503": percentiles(shed) if shed else None,
        "server_open_files_peak": max(fds) if fds else None,
        "healthz_during_flood": samples.phase("healthz", t0, t_flood_end),
        "rest_act_during_flood": samples.phase("rest_act", t0, t_flood_end),
        "healthz_200_again_after_flood_s": round(recovered_at - t_flood_end, 2) if recovered_at else None,
    }


# -- the run ----------------------------------------------------------------------------------


def main() -> None:
    from benchmarks.fixtures import build_store

    figures: dict[str, Any] = {}
    loaded, unloaded = _bodies()
    with tempfile.TemporaryDirectory() as tmp_name, _database() as database_url:
        tmp = Path(tmp_name)
        store = build_store(tmp, ENV_NAME, url=database_url)
        _, token = store.create_token("bench-robot", ["infer"], actor="bench")
        _, never_seen = store.create_token("bench-spare", ["infer"], actor="bench")
        store.close()
        url = make_url(database_url)
        proxy = TcpProxy((url.host or "127.0.0.1", url.port or 5432))
        through = url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        try:
            with _server(tmp, "faults", through, COEXIST_REQUIRE_INFER_TOKEN="true") as (rest, grpc_port, _):
                base = f"http://127.0.0.1:{rest}"
                for i, (name, fault) in enumerate((("outage", proxy.cut), ("hang", proxy.hang))):
                    def probes(i: int = i) -> dict[str, Any]:
                        with ThreadPoolExecutor(2) as pool:  # together, each within the fault
                            unknown = pool.submit(_once, base, loaded, never_seen)
                            not_loaded = pool.submit(_once, base, unloaded[i], token)
                            return {"never_seen_token": unknown.result(),
                                    "policy_not_loaded": not_loaded.result()}

                    print(f"   {name}: {OUTAGE_S:.0f} s", flush=True)
                    figures[name] = _fault_run(rest, grpc_port, token, fault, proxy.restore, probes)
                    wait_ready(base, timeout=60)
        finally:
            proxy.close()
        print("   slow clients up to the connection cap", flush=True)
        figures["slow_clients"] = _slow_clients(tmp, 1024, 10.0)
    for name in ("outage", "hang"):
        rest_d, grpc_d = figures[name]["rest_act"]["during"], figures[name]["grpc_act"]["during"]
        print(f"   {name}: REST failed {rest_d['failed']}/{rest_d['requests']}, gRPC failed "
              f"{grpc_d['failed']}/{grpc_d['requests']}, /healthz max "
              f"{figures[name]['healthz']['during'].get('max_ms')} ms", flush=True)
    s = figures["slow_clients"]
    print(f"   slow clients: held {s['held_until_the_body_timeout']}, shed {s['shed_503']}, "
          f"answers {s['answers']}", flush=True)
    write_result("faults", figures, case=f"{ENV_NAME}: 1 focal agent, 1 other with a known goal; greedy",
                 clients=f"{REST_THREADS} REST + {GRPC_THREADS} gRPC threads, one infer token; "
                 "/healthz every 50 ms on a new connection",
                 database="PostgreSQL behind tests/faults.py (cut = connections dropped and refused; "
                 "hang = connections open, nothing forwarded)",
                 note="server, clients, proxy and PostgreSQL share the machine's 2 cores")


if __name__ == "__main__":
    main()
