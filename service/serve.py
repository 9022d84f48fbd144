"""`coexist serve`: the REST and gRPC APIs over one engine, in one process and one event loop.

SIGTERM or SIGINT drains: readiness turns 503 (and gRPC health NOT_SERVING) so a load balancer
sends new requests elsewhere, no new connections are accepted, requests in flight complete
(up to ``grace`` seconds), then the process exits 0.

``--workers N`` (N > 1): :func:`service.supervisor.supervise` forks N worker processes, each
running :func:`serve` with its own engine and cache on the same REST and gRPC ports (SO_REUSEPORT,
:func:`reuse_port_socket`: the kernel hands each new connection to one of them).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
import os
import signal
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import uvicorn
from prometheus_client import Gauge
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
from service.rest import create_app
from service.rest.app import authenticator

log = logging.getLogger("coexist.serve")


class _Server(uvicorn.Server):
    """uvicorn without its own signal handlers: the serve loop drains both protocols together."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


@dataclass(frozen=True)
class ServeOptions:
    """Where to listen and how long to drain."""

    rest_host: str = "127.0.0.1"
    rest_port: int = 8000
    grpc_host: str = "127.0.0.1"
    grpc_port: int | None = 50051
    grace_s: float = 10.0
    drain_delay_s: float = 0.0
    """After SIGTERM, how long readiness reports 503 while the listeners still accept, so a load
    balancer takes the replica out before connections are refused (and queued ones reset)."""
    log_level: str = "info"
    workers: int = 1
    """Server processes on these ports; 1 is this process alone (no supervisor)."""
    worker: int | None = None
    """Set in a worker of :func:`supervise`: its number, 1 … ``workers``."""


async def serve(store: PolicyStore, settings: ServiceSettings, options: ServeOptions, *,
                ready: Callable[[], None] | None = None) -> None:
    """Run until SIGTERM/SIGINT, then drain and return.

    A worker (``options.worker`` set) binds REST with SO_REUSEPORT, names itself in /metrics
    (``coexist_worker_info``) and in an ``X-Coexist-Worker`` header, and calls ``ready`` where a
    single process prints the line saying where it serves.
    """
    # These networks are far too small for intra-op parallelism: on a busy machine a second torch
    # thread that is not scheduled stalls every matmul (steps became many times slower during an
    # evaluation beside other work). The serving process sets it; an engine in another process
    # (an in-process evaluation) leaves that process's setting alone.
    import torch

    torch.set_num_threads(settings.torch_threads)
    engine = Engine(store, settings)
    engine.start()
    # Secure by default: off loopback, even the per-step endpoints need an infer token.
    loopback = options.rest_host in ("127.0.0.1", "localhost", "::1") or options.rest_host.startswith("127.")
    auth = authenticator(engine, settings, require_infer_token=not loopback)
    app = create_app(engine, settings, auth=auth)
    asgi: ASGIApp = app
    sockets: list[socket.socket] | None = None
    if options.worker is not None:
        Gauge("coexist_worker_info", "The worker of `coexist serve --workers N` that answered this "
              "scrape: each worker has its own figures.", ["worker", "workers", "pid"],
              registry=app.state.metrics_registry
              ).labels(str(options.worker), str(options.workers), str(os.getpid())).set(1)
        asgi = _WorkerHeader(app, options.worker)
        sockets = [reuse_port_socket(options.rest_host, options.rest_port)]
    config = uvicorn.Config(asgi, host=options.rest_host, port=options.rest_port,
                            log_level=options.log_level, access_log=False,
                            timeout_graceful_shutdown=int(max(1, options.grace_s)),
                            limit_concurrency=settings.max_connections,
                            timeout_keep_alive=int(max(1, settings.keep_alive_s)),
                            lifespan="off")
    rest = _Server(config)
    grpc_server: Any = None
    grpc_mod: Any = None
    if options.grpc_port is not None:
        grpc_mod = importlib.import_module("service.grpc.server")
        grpc_server = await grpc_mod.create_server(engine, options.grpc_host, options.grpc_port,
                                                   max_message_bytes=settings.max_body_bytes, auth=auth)
        await grpc_mod.start(grpc_server)

    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stopping.set)
    rest_task = asyncio.create_task(rest.serve(sockets=sockets))
    while not rest.started and not rest_task.done():
        await asyncio.sleep(0.01)
    if rest.started and options.worker is None:
        print(serving_line(options, grpc_mod.bound_port(grpc_server) if grpc_server is not None
                           else None), flush=True)
    elif rest.started and ready is not None:
        ready()
    waiter = asyncio.create_task(stopping.wait())
    await asyncio.wait({rest_task, waiter}, return_when=asyncio.FIRST_COMPLETED)
    log.info("draining: readiness now 503, waiting up to %.0f s for requests in flight",
             options.grace_s)
    app.state.draining = True
    if options.drain_delay_s > 0:
        await asyncio.sleep(options.drain_delay_s)
    rest.should_exit = True
    if grpc_server is not None:
        await grpc_mod.stop(grpc_server, options.grace_s)
    await rest_task
    waiter.cancel()
    engine.stop()
    auth.close()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.remove_signal_handler(sig)


def serving_line(options: ServeOptions, grpc_port: int | None) -> str:
    """What `coexist serve` prints once it serves (with workers: once, when every one does)."""
    where = f"http://{options.rest_host}:{options.rest_port}"
    grpc_where = f", gRPC on {options.grpc_host}:{grpc_port}" if grpc_port is not None else ""
    workers = f", {options.workers} workers" if options.workers > 1 else ""
    return f"coexist serving REST on {where} (API docs: {where}/docs){grpc_where}{workers}"


class _WorkerHeader:
    """``X-Coexist-Worker: N`` on every HTTP answer of a worker: which process answered."""

    def __init__(self, app: ASGIApp, worker: int) -> None:
        self.app = app
        self.header = (b"x-coexist-worker", str(worker).encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_named(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", ()), self.header]
            await send(message)

        await self.app(scope, receive, send_named)


def reuse_port_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` with SO_REUSEPORT, not listening yet.

    Each worker binds one for REST and listens on it (grpc sets SO_REUSEPORT itself on Linux):
    the kernel hands each new connection to one of the listening sockets. The supervisor binds
    one per port that it never listens on: it holds the port across worker restarts (and picks it
    for port 0); a socket that does not listen is handed no connection.

    The protocol is named: asyncio sets TCP_NODELAY on an accepted connection only when its
    socket says IPPROTO_TCP (with 0, every answer waited ~40 ms for the client's delayed ACK).
    """
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM,
                         socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock
