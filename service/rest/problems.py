"""RFC 9457 problem details (``application/problem+json``): the one shape of every REST error,
for the routes (``service.rest.app``) and the limits in front of them (``service.rest.limits``)."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi.responses import Response

from service.errors import ServiceError

PROBLEM = "application/problem+json"


def problem(status: int, title: str, detail: str, field: str | None = None) -> Response:
    """An RFC 9457 problem+json response."""
    body: dict[str, Any] = {
        "type": f"urn:coexist:problem:{title.lower().replace(' ', '-')}",
        "title": title,
        "status": status,
        "detail": detail,
    }
    if field is not None:
        body["field"] = field
    return Response(orjson.dumps(body), status_code=status, media_type=PROBLEM)


def service_problem(exc: ServiceError) -> Response:
    """The problem response for a service error (401s say how to authenticate)."""
    response = problem(exc.status, exc.title, exc.message, exc.field)
    if exc.status == 401:
        response.headers["www-authenticate"] = 'Bearer realm="coexist"'
    return response
