"""The service's errors, defined once; each adapter maps them once (REST status, gRPC code)."""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
import uuid
from collections.abc import Iterator

from policy_store import errors as store_errors

_log = logging.getLogger("coexist.service")


class ServiceError(Exception):
    """Base class. ``status`` is the HTTP status, ``grpc_code`` the name of a grpc.StatusCode."""

    status = 500
    grpc_code = "INTERNAL"
    title = "Internal error"

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidRequestError(ServiceError):
    """The request is malformed or inconsistent with the environment's declared interface."""

    status = 422
    grpc_code = "INVALID_ARGUMENT"
    title = "Invalid request"


class NotFoundError(ServiceError):
    """An environment, policy, alias or version that the store does not have."""

    status = 404
    grpc_code = "NOT_FOUND"
    title = "Not found"


class NotServableError(ServiceError):
    """The store has it, but it may not be served (an alias pointing at a deprecated version)."""

    status = 409
    grpc_code = "FAILED_PRECONDITION"
    title = "Not servable"


class UnauthorizedError(ServiceError):
    """No token, or one that is not valid (never saying which)."""

    status = 401
    grpc_code = "UNAUTHENTICATED"
    title = "Unauthorized"


class ForbiddenError(ServiceError):
    """A valid token without the scope the call needs."""

    status = 403
    grpc_code = "PERMISSION_DENIED"
    title = "Forbidden"


class ConflictError(ServiceError):
    """The state moved: a compare-and-set lost, or the name is taken."""

    status = 409
    grpc_code = "ABORTED"
    title = "Conflict"


class RequestTimeoutError(ServiceError):
    """The request's body did not arrive in time."""

    status = 408
    grpc_code = "DEADLINE_EXCEEDED"
    title = "Request timeout"


class UnsupportedMediaTypeError(ServiceError):
    """A body that is not sent as JSON where JSON is what the route reads."""

    status = 415
    grpc_code = "INVALID_ARGUMENT"
    title = "Unsupported media type"


class PayloadTooLargeError(ServiceError):
    """The request body is over the configured limit."""

    status = 413
    grpc_code = "RESOURCE_EXHAUSTED"
    title = "Payload too large"


class UnavailableError(ServiceError):
    """The store cannot be reached and what is needed is not loaded; try again."""

    status = 503
    grpc_code = "UNAVAILABLE"
    title = "Unavailable"


@contextlib.contextmanager
def store_call(field: str | None = None) -> Iterator[None]:
    """Around a store call made for a request: its store errors raised as the service's
    (:func:`from_store_error`), naming ``field``. The registry routes and the console use it."""
    try:
        yield
    except store_errors.StoreError as exc:
        raise from_store_error(exc, field) from None


def from_store_error(exc: store_errors.StoreError, field: str | None = None, *,
                     public: bool = True) -> ServiceError:
    """The service error for a store error met while serving a request.

    An outage or a failed verification is told to a client (``public``) without what only the
    operators should see — the database's host and port, the artifact root's path: a generic
    detail and an incident id, and the whole message goes to the log under that id (at most one
    line per kind of failure every few seconds, with a count of the ones in between). The
    ``coexist`` command, run by an operator, passes ``public=False`` and gets the message itself.
    """
    message = str(exc)
    if public and isinstance(exc, store_errors.StoreUnavailableError | store_errors.StoreNotMigratedError
                             | store_errors.ArtifactIntegrityError):
        incident = _incidents.record(exc)
        artifact = isinstance(exc, store_errors.ArtifactIntegrityError)
        what = "a policy artifact failed verification" if artifact else "the policy store is unavailable"
        return UnavailableError(f"{what}; retry later, or give the operators incident {incident}", field)
    if isinstance(exc, store_errors.InvalidInputError):
        return InvalidRequestError(message, field or exc.field)
    if isinstance(exc, store_errors.NotFoundError):
        return NotFoundError(message, field)
    if isinstance(exc, store_errors.DeprecatedVersionError):
        return NotServableError(message, field)
    if isinstance(exc, store_errors.ConflictError | store_errors.AlreadyExistsError):
        return ConflictError(message, field)
    if isinstance(exc, store_errors.StoreUnavailableError | store_errors.StoreNotMigratedError):
        return UnavailableError(message)
    if isinstance(exc, store_errors.ArtifactIntegrityError):
        return UnavailableError(f"policy artifact failed verification: {message}", field)
    return ServiceError(message, field)


class _Incidents:
    """Ids for failures told to clients, and their log lines, rate-limited per kind of failure."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s = every_s
        self._lock = threading.Lock()
        self._last: dict[str, tuple[float, int]] = {}  # kind → (when its last line was logged, since)

    def record(self, exc: Exception) -> str:
        incident = uuid.uuid4().hex[:12]
        kind = type(exc).__name__
        now = time.monotonic()
        with self._lock:
            last, suppressed = self._last.get(kind, (-math.inf, 0))
            if now - last < self.every_s:
                self._last[kind] = (last, suppressed + 1)
                return incident
            self._last[kind] = (now, 0)
        more = f" ({suppressed} more since the last line)" if suppressed else ""
        _log.error("incident %s: %s: %s%s", incident, kind, exc, more)
        return incident


_incidents = _Incidents()


class ServiceCallError(Exception):
    """A client's call the service refused: ``status`` (HTTP status or gRPC code name), ``field``.

    Raised by the clients (``service.client``, ``service.grpc.client``); it lives here, beside the
    server's errors, so that the ``coexist`` command can name it without the ``serve`` extra.
    """

    def __init__(self, status: int | str, message: str, field: str | None = None) -> None:
        super().__init__(f"{status}: {message}")
        self.status, self.message, self.field = status, message, field
