"""Load on loopback: p50/p99 latency and throughput of REST `/v1/act` and gRPC `ActStream` at 1, 16
and 64 concurrent clients, for one replica and for two behind a load balancer.

The case is the foraging one of bench_rest (one focal agent, one other whose goal is known: 512
floats of payload), so the figures are about serving, not about the networks. Replicas are real
`coexist serve` processes over one SQLite store (the per-step path reads no database: aliases are
cached and polled). The load balancer is HAProxy when it is installed (`apt-get install haproxy`;
HTTP/1.1 for REST, HTTP/2 per call for gRPC), otherwise a small asyncio TCP proxy of this file
(round-robin per connection); the result names which. Clients are threads in two processes
(one for a single client), each thread with its own connection: a REST client sends pre-encoded
bodies with httpx, a gRPC client steps one `ActStream` episode with `GrpcClient.stream`.

Everything shares the machine's 2 cores — replicas, the balancer and the clients — so the
two-replica figures show what the balancer costs here more than what a second host would add.

Also, into ``benchmarks/results/load_workers.json``: one replica with ``--workers 2`` against
``--workers 1``, both up at once and measured in turn (``COEXIST_BENCH_WORKERS_ROUNDS`` rounds,
default 2), REST and ActStream at 16 clients: the issue's target is ≥ 1.7× the requests per
second. The file records the load average before the run, since other work on the machine
takes cores from the second worker; ``COEXIST_BENCH_MACHINE_NOTE`` adds a note of the run's
own.

Run: ``.venv/bin/python -m benchmarks.run load`` (``COEXIST_BENCH_LOAD_S`` seconds per figure,
default 5); ``COEXIST_BENCH_LOAD_PARTS=workers`` runs only the workers comparison (``replicas``
only the replicas, ``batching`` only the batching comparison; comma-separated).

Also, into ``benchmarks/results/load_batching.json``: cooking's `/v1/act` with binary tensors
and dynamic batching on and off (two replicas up at once, measured in turn,
``COEXIST_BENCH_BATCHING_ROUNDS`` rounds, default 2) at 64 clients (target ≥ 3× the requests per
second) and at 1 client (p50 within 10%).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import multiprocessing as mp
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from benchmarks.common import percentiles, write_result
from service.process import free_port, spawn_serve, stop, wait_ready

LEVELS = (1, 16, 64)
SECONDS = float(os.environ.get("COEXIST_BENCH_LOAD_S", "5"))
BATCHING_ROUNDS = int(os.environ.get("COEXIST_BENCH_BATCHING_ROUNDS", "2"))
ENV_NAME = "foraging"


def _case_payloads() -> tuple[bytes, dict[str, Any]]:
    """The REST body, and the same step for a stream (lists of floats)."""
    import orjson

    from benchmarks.fixtures import case_request
    from trainer import envs

    req = case_request(ENV_NAME, 1, history=False, as_lists=True)
    known = envs.make(ENV_NAME).spec().goals[0]
    body = {"env": req.env, "goal": req.goal, "observation": req.observation, "sample": True,
            "others": [{"id": o.id, "observation": o.observation, "goal": known} for o in req.others]}
    step = {"env": req.env, "goal": req.goal, "observation": req.observation,
            "others": [{"id": o.id, "observation": o.observation, "goal": known} for o in req.others]}
    return orjson.dumps(body), step


# -- clients (run in child processes) -----------------------------------------------------------


class _Start:
    """Every client thread warms up, then all start measuring together (across processes)."""

    def __init__(self, threads: int, ready: Any, go: Any, start_at: Any) -> None:
        self.warm = threading.Barrier(threads + 1)
        self.ready, self.go, self.start_at = ready, go, start_at

    def wait(self) -> tuple[float, float]:
        """(start, stop) wall times, once every client everywhere is warm."""
        self.warm.wait(timeout=90)
        self.go.wait(timeout=90)
        return self.start_at.value, self.start_at.value + SECONDS


def _rest_thread(url: str, body: bytes | tuple[bytes, dict[str, str]], start: _Start, out: list[float],
                 errors: list[int]) -> None:
    import httpx

    headers = {"content-type": "application/json"}
    if isinstance(body, tuple):  # a binary body (service.client.encode_act) and its headers
        body, headers = body
    with httpx.Client(timeout=30) as client:
        try:
            for _ in range(3):
                client.post(url, content=body, headers=headers)
        except httpx.HTTPError:
            errors.append(1)  # counted; the thread still joins the start, or it would hold it up
        start_at, stop_at = start.wait()
        time.sleep(max(0.0, start_at - time.time()))
        while time.time() < stop_at:
            t0 = time.perf_counter()
            try:
                ok = client.post(url, content=body, headers=headers).status_code == 200
            except httpx.HTTPError:
                ok = False
            out.append(time.perf_counter() - t0)
            if not ok:
                errors.append(1)


def _stream_thread(target: str, step: dict[str, Any], seed: int, start: _Start, out: list[float],
                   errors: list[int]) -> None:
    from service.grpc.client import GrpcClient, StreamAgent

    others = [StreamAgent(o["id"], o["observation"], goal=o["goal"]) for o in step["others"]]
    with GrpcClient(target, timeout=60) as client, \
            client.stream(step["env"], step["goal"], sample=True, seed=seed) as episode:
        try:
            for _ in range(3):
                episode.step(step["observation"], others)
        except Exception:
            errors.append(1)
            start.wait()
            return
        start_at, stop_at = start.wait()
        time.sleep(max(0.0, start_at - time.time()))
        while time.time() < stop_at:
            t0 = time.perf_counter()
            try:
                episode.step(step["observation"], others)
            except Exception:  # counted, and the episode is over for this client
                errors.append(1)
                return
            out.append(time.perf_counter() - t0)


def _client_process(kind: str, target: str, payload: Any, threads: int, first_seed: int,
                    ready: Any, go: Any, start_at: Any, results: Any) -> None:
    samples: list[float] = []
    errors: list[int] = []
    start = _Start(threads, ready, go, start_at)
    workers = []
    for i in range(threads):
        if kind == "rest":
            args: tuple[Any, ...] = (target, payload, start, samples, errors)
            workers.append(threading.Thread(target=_rest_thread, args=args))
        else:
            args = (target, payload, first_seed + i, start, samples, errors)
            workers.append(threading.Thread(target=_stream_thread, args=args))
    for w in workers:
        w.start()
    start.warm.wait(timeout=90)
    ready.put(1)
    for w in workers:
        w.join()
    results.put((samples, len(errors)))


def _measure(kind: str, target: str, payload: Any, clients: int) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    results, ready, go, start_at = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Value("d", 0.0)
    processes = 1 if clients == 1 else 2
    procs = []
    for p in range(processes):
        threads = clients // processes + (1 if p < clients % processes else 0)
        procs.append(ctx.Process(target=_client_process, args=(
            kind, target, payload, threads, 1000 * p, ready, go, start_at, results)))
    for proc in procs:
        proc.start()
    for _ in procs:  # every client connected and warm
        ready.get(timeout=90)
    start_at.value = time.time() + 0.2
    go.set()
    samples: list[float] = []
    errors = 0
    for _ in procs:
        part, errs = results.get(timeout=SECONDS + 120)
        samples += part
        errors += errs
    for proc in procs:
        proc.join(timeout=30)
    if not samples:
        raise RuntimeError(f"{kind} at {clients} clients: no call completed ({errors} errors)")
    return {"clients": clients, "requests_per_s": round(len(samples) / SECONDS, 1), "errors": errors,
            **{k: round(v, 3) if isinstance(v, float) else v for k, v in percentiles(samples).items()}}


# -- servers and the balancer -------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process and its descendants have used so far (Linux)."""
    total, pending = 0.0, [pid]
    while pending:
        p = pending.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            pending += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except (OSError, IndexError, ValueError):
            continue
    return total


@contextlib.contextmanager
def _replica(tmp: Path, index: int, workers: int = 1, pids: list[int] | None = None,
             settings: dict[str, str] | None = None) -> Iterator[tuple[int, int]]:
    rest, grpc_port = free_port(), free_port()
    env = {"COEXIST_DATABASE_URL": f"sqlite:///{tmp}/bench.sqlite",
           "COEXIST_ARTIFACT_ROOT": f"{tmp}/artifacts", "COEXIST_TORCH_THREADS": "1",
           **(settings or {})}
    with (tmp / f"replica-{index}.log").open("wb") as log:
        proc = spawn_serve(rest, grpc_port, env=env, stdout=log, stderr=subprocess.STDOUT,
                           extra=["--workers", str(workers)])
    if pids is not None:
        pids.append(proc.pid)
    try:
        wait_ready(f"http://127.0.0.1:{rest}", proc, timeout=90)
        yield rest, grpc_port
    finally:
        stop(proc)


HAPROXY_CFG = """global
    maxconn 4096
defaults
    mode http
    timeout connect 2s
    timeout client 60s
    timeout server 60s
    timeout tunnel 1h
frontend rest
    bind 127.0.0.1:{rest}
    default_backend rest_replicas
backend rest_replicas
    balance roundrobin
{rest_servers}
frontend grpc
    bind 127.0.0.1:{grpc} proto h2
    default_backend grpc_replicas
backend grpc_replicas
    balance roundrobin
{grpc_servers}
"""


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except (ConnectionError, asyncio.CancelledError):
        pass
    finally:
        with contextlib.suppress(Exception):
            writer.close()


def _tcp_proxy(listen: list[tuple[int, list[int]]]) -> None:
    """Round-robin TCP proxy: each (port, backend ports) pair, per connection."""

    async def main() -> None:
        servers = []
        for port, backends in listen:
            turn = itertools.cycle(backends)

            async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                             turn: Iterator[int] = turn) -> None:
                try:
                    up_reader, up_writer = await asyncio.open_connection("127.0.0.1", next(turn))
                except OSError:
                    writer.close()
                    return
                await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))

            servers.append(await asyncio.start_server(handle, "127.0.0.1", port))
        await asyncio.gather(*(s.serve_forever() for s in servers))

    asyncio.run(main())


@contextlib.contextmanager
def _balancer(tmp: Path, replicas: list[tuple[int, int]]) -> Iterator[tuple[int, int, str]]:
    rest, grpc_port = free_port(), free_port()
    haproxy = shutil.which("haproxy")
    if haproxy:
        cfg = tmp / "haproxy.cfg"
        cfg.write_text(HAPROXY_CFG.format(
            rest=rest, grpc=grpc_port,
            rest_servers="\n".join(f"    server r{i} 127.0.0.1:{r}" for i, (r, _) in enumerate(replicas)),
            grpc_servers="\n".join(f"    server g{i} 127.0.0.1:{g} proto h2"
                                   for i, (_, g) in enumerate(replicas))))
        version = subprocess.run([haproxy, "-v"], capture_output=True, text=True).stdout.split("\n")[0]
        proc = subprocess.Popen([haproxy, "-f", str(cfg), "-db"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            wait_ready(f"http://127.0.0.1:{rest}", timeout=90, path="/healthz")
            yield rest, grpc_port, version.strip()
        finally:
            proc.terminate()
            proc.wait(timeout=10)
        return
    ctx = mp.get_context("spawn")
    proxy = ctx.Process(target=_tcp_proxy, args=([(rest, [r for r, _ in replicas]),
                                                   (grpc_port, [g for _, g in replicas])],), daemon=True)
    proxy.start()
    try:
        wait_ready(f"http://127.0.0.1:{rest}", timeout=90, path="/healthz")
        yield rest, grpc_port, "asyncio TCP proxy (benchmarks/bench_load.py), round-robin per connection"
    finally:
        proxy.terminate()
        proxy.join(timeout=10)


def _run_levels(rest: int, grpc_port: int, body: bytes, step: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"rest_act": {}, "grpc_actstream": {}}
    for clients in LEVELS:
        out["rest_act"][str(clients)] = _measure("rest", f"http://127.0.0.1:{rest}/v1/act", body, clients)
        out["grpc_actstream"][str(clients)] = _measure("grpc", f"127.0.0.1:{grpc_port}", step, clients)
        print(f"   {clients:>2} clients: REST {out['rest_act'][str(clients)]['requests_per_s']:>7.1f}/s "
              f"p50 {out['rest_act'][str(clients)]['p50_ms']:.2f} ms | ActStream "
              f"{out['grpc_actstream'][str(clients)]['requests_per_s']:>7.1f}/s "
              f"p50 {out['grpc_actstream'][str(clients)]['p50_ms']:.2f} ms", flush=True)
    return out


WORKERS_CLIENTS = 16
WORKERS_ROUNDS = int(os.environ.get("COEXIST_BENCH_WORKERS_ROUNDS", "2"))


def _workers_figures(tmp: Path, body: bytes, step: dict[str, Any]) -> dict[str, Any]:
    """REST and ActStream at 16 clients on `coexist serve --workers 2` and `--workers 1`, both
    up at once and measured in turn, so that both see the same machine."""
    out: dict[str, Any] = {"rounds": [], "mean_requests_per_s": {}, "ratio_2_to_1": {}}
    pids: list[int] = []
    with _replica(tmp, 11, workers=1, pids=pids) as one, _replica(tmp, 12, workers=2, pids=pids) as two:
        for round_ in range(WORKERS_ROUNDS):
            figures: dict[str, Any] = {}
            for workers, (rest, grpc_port), pid in (("1", one, pids[0]), ("2", two, pids[1])):
                figures[workers] = {}
                for name, kind, target, payload in (
                        ("rest_act", "rest", f"http://127.0.0.1:{rest}/v1/act", body),
                        ("grpc_actstream", "grpc", f"127.0.0.1:{grpc_port}", step)):
                    cpu = _cpu_s(pid)
                    figure = _measure(kind, target, payload, WORKERS_CLIENTS)
                    # The servers' CPU per answer (warm-up included): what a free core would turn
                    # into throughput.
                    figure["server_cpu_ms_per_request"] = round(
                        (_cpu_s(pid) - cpu) * 1e3 / max(1, figure["n"]), 3)
                    figures[workers][name] = figure
                print(f"   round {round_ + 1}, --workers {workers}: REST "
                      f"{figures[workers]['rest_act']['requests_per_s']:>7.1f}/s "
                      f"({figures[workers]['rest_act']['server_cpu_ms_per_request']:.2f} ms CPU each) | "
                      f"ActStream {figures[workers]['grpc_actstream']['requests_per_s']:>7.1f}/s "
                      f"({figures[workers]['grpc_actstream']['server_cpu_ms_per_request']:.2f} ms CPU each)",
                      flush=True)
            out["rounds"].append(figures)
    for kind in ("rest_act", "grpc_actstream"):
        means = {w: round(sum(r[w][kind]["requests_per_s"] for r in out["rounds"]) / len(out["rounds"]), 1)
                 for w in ("1", "2")}
        out["mean_requests_per_s"][kind] = means
        out.setdefault("mean_server_cpu_ms_per_request", {})[kind] = {
            w: round(sum(r[w][kind]["server_cpu_ms_per_request"] for r in out["rounds"])
                     / len(out["rounds"]), 3) for w in ("1", "2")}
        out["ratio_2_to_1"][kind] = round(means["2"] / means["1"], 2)
    print(f"   --workers 2 / --workers 1 at {WORKERS_CLIENTS} clients: REST "
          f"{out['ratio_2_to_1']['rest_act']:.2f}×, ActStream {out['ratio_2_to_1']['grpc_actstream']:.2f}× "
          "(target ≥ 1.7×)", flush=True)
    return out


def _batching_figures(tmp: Path) -> dict[str, Any]:
    """Cooking's `/v1/act` (3 others with histories, binary tensors) with dynamic batching on and
    off, both replicas up at once and measured in turn, at 1 and 64 clients."""
    from benchmarks.fixtures import case_request
    from service.client import encode_act

    payload = encode_act(case_request("cooking", 3, history=True, seed=0))
    out: dict[str, Any] = {"rounds": []}
    with _replica(tmp, 21, settings={"COEXIST_BATCHING": "true"}) as on, \
            _replica(tmp, 22, settings={"COEXIST_BATCHING": "false"}) as off:
        for round_ in range(BATCHING_ROUNDS):
            figures: dict[str, Any] = {}
            for name, (rest, _) in (("on", on), ("off", off)):
                url = f"http://127.0.0.1:{rest}/v1/act"
                figures[name] = {f"{c}_clients": _measure("rest", url, payload, c) for c in (1, 64)}
                print(f"   round {round_ + 1}, batching {name}: 64 clients "
                      f"{figures[name]['64_clients']['requests_per_s']:>7.1f}/s, 1 client p50 "
                      f"{figures[name]['1_clients']['p50_ms']:.2f} ms", flush=True)
            out["rounds"].append(figures)

    def mean(setting: str, clients: int, key: str) -> float:
        return sum(r[setting][f"{clients}_clients"][key] for r in out["rounds"]) / len(out["rounds"])

    out["requests_per_s_64_on_to_off"] = round(mean("on", 64, "requests_per_s")
                                               / mean("off", 64, "requests_per_s"), 2)
    out["p50_1_client_on_to_off"] = round(mean("on", 1, "p50_ms") / mean("off", 1, "p50_ms"), 3)
    print(f"   batching on / off: {out['requests_per_s_64_on_to_off']:.2f}× the requests/s at 64 "
          f"clients (target ≥ 3×); p50 at 1 client {out['p50_1_client_on_to_off']:.2f}× (target ≤ 1.1×)",
          flush=True)
    return out


def main() -> None:
    from benchmarks.fixtures import COOKING_RIGHT_GOALS, build_store

    parts = set(os.environ.get("COEXIST_BENCH_LOAD_PARTS", "replicas,workers,batching").split(","))
    body, step = _case_payloads()
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        build_store(tmp, ENV_NAME).close()
        if "batching" in parts:
            cooking = tmp / "cooking"
            cooking.mkdir()
            build_store(cooking, "cooking", COOKING_RIGHT_GOALS).close()
            load_before = os.getloadavg()
            batching = _batching_figures(cooking)
            write_result(
                "load_batching", batching, case="cooking: 1 focal agent, 3 others with histories, "
                "4 interaction goals; binary tensors; sampled actions", seconds_per_figure=SECONDS,
                target="batching on ≥ 3× the requests/s of off at 64 clients; p50 at 1 client ≤ 1.1×",
                note="the servers and the clients share the machine's cores",
                load_average_before=[round(x, 2) for x in load_before],
                load_average_after=[round(x, 2) for x in os.getloadavg()])
        if "workers" in parts:
            load_before = os.getloadavg()
            print(f"   one replica, --workers 2 against --workers 1 (load average {load_before[0]:.1f})",
                  flush=True)
            workers = _workers_figures(tmp, body, step)
            extra = {"machine_note": os.environ["COEXIST_BENCH_MACHINE_NOTE"]} \
                if os.environ.get("COEXIST_BENCH_MACHINE_NOTE") else {}
            write_result(
                "load_workers", workers, case=f"{ENV_NAME}: 1 focal agent, 1 other with a known goal "
                "(512 floats); sampled actions", seconds_per_figure=SECONDS,
                clients=f"{WORKERS_CLIENTS} threads in 2 processes, one connection each (the kernel "
                        "spreads connections over the workers)", target="--workers 2 ≥ 1.7× --workers 1",
                note="the servers and the clients share the machine's cores; the load average says how "
                     "busy it was with other work before the run",
                load_average_before=[round(x, 2) for x in load_before],
                load_average_after=[round(x, 2) for x in os.getloadavg()], **extra)
        if "replicas" not in parts:
            return
        with _replica(tmp, 0) as first:
            print("   one replica", flush=True)
            figures["one_replica"] = _run_levels(*first, body, step)
            with _replica(tmp, 1) as second, _balancer(tmp, [first, second]) as (rest, grpc_port, lb):
                print(f"   two replicas behind {lb}", flush=True)
                figures["two_replicas_behind_lb"] = _run_levels(rest, grpc_port, body, step)
                figures["load_balancer"] = lb
    write_result("load", figures, case=f"{ENV_NAME}: 1 focal agent, 1 other with a known goal "
                 "(512 floats); sampled actions", seconds_per_figure=SECONDS,
                 clients="threads in 2 processes (1 for a single client), one connection each",
                 note="replicas, balancer and clients share the machine's 2 cores")


if __name__ == "__main__":
    main()
