"""Dynamic batching: single steps that arrive together run as one stacked forward.

REST ``/v1/act`` and gRPC ``Act``/``ActStream`` hand each step to the :class:`Batcher` of their
engine and event loop. The first step of a batch schedules a flush on the loop's next turn; the
steps whose requests the loop is already working through (read from their sockets in the same
turn) join it, and the flush waits a further turn for as long as more keep arriving (a few turns
at most). So a batch holds only what is already queued: a lone client's step is answered on the
next turn, with no delay. ``batch_delay_s`` (default 0) lets a batch that already holds two or
more steps wait that long for more, as Triton's dynamic batcher does with its queue delay.

A flush answers its steps with :meth:`service.engine.Engine.act_many`: each step gets its own
answer or its own error, and a step that needs the store (a first request, a policy not loaded)
runs off the loop on its own, as without batching (``service.offloop``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

from service.engine import Engine
from service.schema import ActRequest, ActResponse

MAX_TURNS = 8
"""Most loop turns a flush waits while the batch keeps growing."""

_Item = tuple[ActRequest, "asyncio.Future[ActResponse]"]


class Batcher:
    """The steps of one engine on one event loop, queued and answered together."""

    def __init__(self, engine: Engine, off_loop: Callable[[ActRequest], Awaitable[ActResponse]],
                 max_batch: int, delay_s: float = 0.0) -> None:
        self.engine, self._off_loop = engine, off_loop
        self.max_batch, self.delay_s = max_batch, delay_s
        self._pending: list[_Item] = []
        self._scheduled = False
        self._seen = self._turns = 0
        self._delayed = False
        self._tasks: set[asyncio.Task[None]] = set()

    async def act(self, request: ActRequest) -> ActResponse:
        """The step's answer, computed with whatever else is queued."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[ActResponse] = loop.create_future()
        self._pending.append((request, future))
        if len(self._pending) >= self.max_batch:
            self._flush()
        elif not self._scheduled:
            self._scheduled, self._seen, self._turns = True, len(self._pending), 0
            loop.call_soon(self._turn)
        return await future

    def _turn(self) -> None:
        count = len(self._pending)
        if count == 0:
            self._scheduled = self._delayed = False
            return
        loop = asyncio.get_running_loop()
        if count > self._seen and self._turns < MAX_TURNS:
            self._seen, self._turns = count, self._turns + 1
            loop.call_soon(self._turn)
            return
        if count > 1 and self.delay_s > 0 and not self._delayed:
            self._delayed = True
            loop.call_later(self.delay_s, self._turn)
            return
        self._scheduled = self._delayed = False
        self._flush()

    def _flush(self) -> None:
        items, self._pending = self._pending, []
        live = [(req, fut) for req, fut in items if not fut.done()]  # a cancelled client's is done
        if not live:
            return
        try:
            answers = self.engine.act_many([req for req, _ in live], cached=True)
        except Exception as exc:  # a bug, not a bad request: every step of the batch hears of it
            for _, fut in live:
                if not fut.done():
                    fut.set_exception(exc)
            return
        answered = 0
        for (req, fut), answer in zip(live, answers, strict=True):
            if answer is None:
                task = asyncio.get_running_loop().create_task(self._store_step(req, fut))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
            elif fut.done():
                continue
            elif isinstance(answer, ActResponse):
                answered += 1
                fut.set_result(answer)
            else:
                fut.set_exception(answer)
        if answered:  # for /metrics
            self.engine.stats.batches += 1
            self.engine.stats.batched_steps += answered

    async def _store_step(self, request: ActRequest, future: asyncio.Future[ActResponse]) -> None:
        try:
            answer = await self._off_loop(request)
        except BaseException as exc:
            if not future.done():
                future.set_exception(exc)
            if not isinstance(exc, Exception):
                raise
            return
        if not future.done():
            future.set_result(answer)
