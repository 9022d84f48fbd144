"""`coexist serve`: the REST and gRPC APIs over one engine, in one process and one event loop.

SIGTERM or SIGINT drains: readiness turns 503 (and gRPC health NOT_SERVING) so a load balancer
sends new requests elsewhere, no new connections are accepted, requests in flight complete
(up to ``grace`` seconds), then the process exits 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import uvicorn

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


async def serve(store: PolicyStore, settings: ServiceSettings, options: ServeOptions) -> None:
    """Run until SIGTERM/SIGINT, then drain and return."""
    engine = Engine(store, settings)  # sets torch's intra-op threads (settings.torch_threads)
    engine.start()
    # Secure by default: off loopback, even the per-step endpoints need an infer token.
    loopback = options.rest_host in ("127.0.0.1", "localhost", "::1") or options.rest_host.startswith("127.")
    auth = authenticator(engine, settings, require_infer_token=not loopback)
    app = create_app(engine, settings, auth=auth)
    config = uvicorn.Config(app, host=options.rest_host, port=options.rest_port,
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
    rest_task = asyncio.create_task(rest.serve())
    while not rest.started and not rest_task.done():
        await asyncio.sleep(0.01)
    if rest.started:
        where = f"http://{options.rest_host}:{options.rest_port}"
        grpc_where = (f", gRPC on {options.grpc_host}:{grpc_mod.bound_port(grpc_server)}"
                      if grpc_server is not None else "")
        print(f"coexist serving REST on {where} (API docs: {where}/docs){grpc_where}", flush=True)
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
