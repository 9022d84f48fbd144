"""Request limits every route shares, in front of the application (pure ASGI).

- **Body size.** A body over the limit is refused with 413 before the route sees it: by its
  ``Content-Length`` without reading a byte, and a body sent without one (chunked) as soon as the
  bytes read pass the limit. The limit is ``COEXIST_MAX_BODY_BYTES`` for every route but policy
  uploads (``POST /v1/versions``), which have ``COEXIST_MAX_UPLOAD_BYTES``.
- **Body time.** A body must arrive within ``COEXIST_BODY_READ_S`` (10 s) of the request's
  start: one trickled in, or one whose sender went quiet, is a 408, so half-sent requests cannot
  pile up. A client that goes away mid-body is one DEBUG line, not a traceback.
- **JSON where JSON is read.** The per-step routes read JSON only: another declared media type, or
  none, is a 415 (:func:`require_json`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from starlette.requests import ClientDisconnect, Request

from service.errors import PayloadTooLargeError, RequestTimeoutError, ServiceError, UnsupportedMediaTypeError
from service.rest.problems import service_problem

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

UPLOAD_ROUTES = {("POST", "/v1/versions")}


log = logging.getLogger("coexist.rest")


class _Refused(Exception):
    def __init__(self, error: ServiceError) -> None:
        self.error = error


class BodyLimit:
    """413 for any request body over its route's limit, 408 for one that takes too long."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, max_upload_bytes: int,
                 body_read_s: float = 10.0) -> None:
        self.app, self.max_body, self.max_upload = app, max_body_bytes, max_upload_bytes
        self.body_read_s = body_read_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_upload if (scope["method"], scope["path"]) in UPLOAD_ROUTES else self.max_body
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            detail = f"the body has {int(declared)} bytes; the limit is {limit}"
            await _problem(scope, receive, send, PayloadTooLargeError(detail))
            return
        seen, started, deadline = 0, False, time.monotonic() + self.body_read_s

        async def counted() -> Message:
            nonlocal seen
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise _Refused(RequestTimeoutError(
                    f"the body did not arrive within {self.body_read_s:g} s")) from None
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _Refused(PayloadTooLargeError(f"the body is over the limit of {limit} bytes"))
            return message

        async def watched(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, watched)
        except _Refused as refused:
            if started:  # the route already answered part of it: nothing more can be said
                raise
            await _problem(scope, receive, send, refused.error)
        except ClientDisconnect:
            log.debug("%s %s: the client went away before its body was read", scope["method"],
                      scope["path"])


async def _problem(scope: Scope, receive: Receive, send: Send, error: ServiceError) -> None:
    """The routes' problem response; the connection closes (what is left of the body is unread)."""
    response = service_problem(error)
    response.headers["connection"] = "close"
    await response(scope, receive, send)


def require_json(request: Request) -> None:
    """415 unless the body is declared as JSON (``application/json`` or ``application/*+json``)."""
    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/") and media.endswith("+json")):
        raise UnsupportedMediaTypeError(
            f"send the body as application/json (Content-Type was {media or 'missing'})", "content-type")
