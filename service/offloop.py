"""Store I/O off the event loop, bounded in time, for the adapters that run on one (REST, gRPC).

A step whose environment, aliases and policies are all loaded is answered on the loop, as
before: no thread hop (:meth:`Engine.act_cached`). A step that must ask the store — a first
request, a policy not loaded yet — runs on a small pool of its own, and waits at most
``COEXIST_STORE_WAIT_S``: a database that hangs then costs that request a 503, not the whole
server. The thread keeps waiting for the database and fills the cache if it answers; the pool is
small and one per engine (REST and gRPC share it), so a hung database holds a few threads, never
the loop. Token checks that need the store go the same way.
"""

from __future__ import annotations

import asyncio
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from service.batching import Batcher
from service.engine import Engine
from service.errors import UnavailableError
from service.schema import ActRequest, ActResponse

T = TypeVar("T")

STORE_THREADS = 4
_POOLS: weakref.WeakKeyDictionary[Engine, ThreadPoolExecutor] = weakref.WeakKeyDictionary()


class StoreCalls:
    """Where an adapter runs what needs the store: its engine's pool, its own time limit."""

    def __init__(self, engine: Engine, wait_s: float) -> None:
        self.engine, self.wait_s = engine, wait_s
        pool = _POOLS.get(engine)
        if pool is None:
            pool = _POOLS[engine] = ThreadPoolExecutor(STORE_THREADS, thread_name_prefix="coexist-store")
        self._pool = pool
        self._batchers: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, Batcher] = (
            weakref.WeakKeyDictionary())

    async def act(self, request: ActRequest) -> ActResponse:
        """The step's answer; on the loop when nothing needs the store. With dynamic batching
        (``settings.batching``), together with the other steps queued now (``service.batching``)."""
        if self.engine.settings.batching:
            return await self.batcher().act(request)
        answer = self.engine.act_cached(request)
        if answer is not None:
            return answer
        return await self.run(self.engine.act, request)

    def batcher(self) -> Batcher:
        """This adapter's batcher on the running loop."""
        loop = asyncio.get_running_loop()
        batcher = self._batchers.get(loop)
        if batcher is None:
            settings = self.engine.settings
            batcher = self._batchers[loop] = Batcher(
                self.engine, lambda req: self.run(self.engine.act, req), settings.batch_max,
                settings.batch_delay_s)
        return batcher

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the store pool, within ``wait_s`` or an UnavailableError (503)."""
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(loop.run_in_executor(self._pool, fn, *args), self.wait_s)
        except TimeoutError:
            raise UnavailableError(f"the policy store did not answer within {self.wait_s:g} s; "
                                   "retry") from None
