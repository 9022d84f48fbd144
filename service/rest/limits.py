"""Request limits every route shares, in front of the application (pure ASGI).

- **Body size.** A body over the limit is refused with 413 before the route sees it: by its
  ``Content-Length`` without reading a byte, and a body sent without one (chunked) as soon as the
  bytes read pass the limit. The limit is ``COEXIST_MAX_BODY_BYTES`` for every route but policy
  uploads (``POST /v1/versions``), which have ``COEXIST_MAX_UPLOAD_BYTES``.
- **JSON where JSON is read.** The per-step routes read JSON only: another declared media type, or
  none, is a 415 (:func:`require_json`).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

import orjson
from starlette.requests import Request

from service.errors import PayloadTooLargeError, UnsupportedMediaTypeError

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

UPLOAD_ROUTES = {("POST", "/v1/versions")}


class _TooLarge(Exception):
    pass


class BodyLimit:
    """413 for any request body over its route's limit."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, max_upload_bytes: int) -> None:
        self.app, self.max_body, self.max_upload = app, max_body_bytes, max_upload_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_upload if (scope["method"], scope["path"]) in UPLOAD_ROUTES else self.max_body
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _problem(send, f"the body has {int(declared)} bytes; the limit is {limit}")
            return
        seen, started = 0, False

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _TooLarge
            return message

        async def watched(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, watched)
        except _TooLarge:
            if started:  # the route already answered part of it: nothing more can be said
                raise
            await _problem(send, f"the body is over the limit of {limit} bytes")


async def _problem(send: Send, detail: str) -> None:
    error = PayloadTooLargeError(detail)
    body = orjson.dumps({"type": "urn:coexist:problem:payload-too-large", "title": error.title,
                         "status": error.status, "detail": detail})
    await send({"type": "http.response.start", "status": error.status,
                "headers": [(b"content-type", b"application/problem+json"),
                            (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def require_json(request: Request) -> None:
    """415 unless the body is declared as JSON (``application/json`` or ``application/*+json``)."""
    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/") and media.endswith("+json")):
        raise UnsupportedMediaTypeError(
            f"send the body as application/json (Content-Type was {media or 'missing'})", "content-type")
