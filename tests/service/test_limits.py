"""The request limits in front of the REST app (``service/rest/limits.py``), at the ASGI level:
a body that never finishes arriving is a 408 within its time, a client that leaves mid-body is
one DEBUG line and no exception, and a body under every limit reaches the route whole."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from service.rest.limits import BodyLimit


async def _echo(request: Request) -> PlainTextResponse:
    return PlainTextResponse(str(len(await request.body())))


def _app(read_s: float) -> Starlette:
    """As the service mounts it: inside Starlette's error middleware, around the routes."""
    return Starlette(routes=[Route("/echo", _echo, methods=["POST"])], middleware=[
        Middleware(BodyLimit, max_body_bytes=1000, max_upload_bytes=1000, body_read_s=read_s)])


def _scope() -> dict[str, Any]:
    return {"type": "http", "method": "POST", "path": "/echo", "headers": [], "query_string": b"",
            "http_version": "1.1", "scheme": "http", "server": ("127.0.0.1", 80),
            "client": ("127.0.0.1", 1), "root_path": ""}


async def _run(messages: list[dict[str, Any]], then_wait: bool, read_s: float) -> tuple[list[Any], float]:
    sent: list[Any] = []
    queue = list(messages)

    async def receive() -> dict[str, Any]:
        if queue:
            return queue.pop(0)
        if then_wait:
            await asyncio.sleep(3600)  # the sender went quiet
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    t = time.monotonic()
    await _app(read_s)(_scope(), receive, send)
    return sent, time.monotonic() - t


def test_a_body_that_stops_arriving_is_a_408_within_its_time() -> None:
    sent, took = asyncio.run(_run([{"type": "http.request", "body": b"ab", "more_body": True}],
                                  then_wait=True, read_s=0.3))
    assert sent[0]["status"] == 408 and b"did not arrive within 0.3 s" in sent[1]["body"]
    # It waited its 0.3 s, and answered then, not after the sender's hour (nor the 10 s default):
    # far above the 0.3 s measured, so that a busy machine does not fail it.
    assert 0.25 < took < 5.0, took


def test_a_client_that_leaves_mid_body_is_one_debug_line(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("DEBUG", logger="coexist.rest"):
        sent, _ = asyncio.run(_run([{"type": "http.request", "body": b"ab", "more_body": True}],
                                   then_wait=False, read_s=5))
    assert sent == []  # nobody to answer
    assert [r.levelname for r in caplog.records] == ["DEBUG"]
    assert "went away" in caplog.records[0].getMessage()


def test_a_body_within_the_limits_reaches_the_route() -> None:
    parts = [{"type": "http.request", "body": b"x" * 300, "more_body": True},
             {"type": "http.request", "body": b"x" * 300, "more_body": False}]
    sent, _ = asyncio.run(_run(parts, then_wait=True, read_s=5))
    assert sent[0]["status"] == 200 and sent[1]["body"] == b"600"
    over = [{"type": "http.request", "body": b"x" * 600, "more_body": True},
            {"type": "http.request", "body": b"x" * 600, "more_body": False}]
    sent, _ = asyncio.run(_run(over, then_wait=True, read_s=5))
    assert sent[0]["status"] == 413
