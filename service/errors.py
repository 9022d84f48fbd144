"""The service's errors, defined once; each adapter maps them once (REST status, gRPC code)."""

from __future__ import annotations

from policy_store import errors as store_errors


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


def from_store_error(exc: store_errors.StoreError, field: str | None = None) -> ServiceError:
    """The service error for a store error met while serving a request."""
    message = str(exc)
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


class ServiceCallError(Exception):
    """A client's call the service refused: ``status`` (HTTP status or gRPC code name), ``field``.

    Raised by the clients (``service.client``, ``service.grpc.client``); it lives here, beside the
    server's errors, so that the ``coexist`` command can name it without the ``serve`` extra.
    """

    def __init__(self, status: int | str, message: str, field: str | None = None) -> None:
        super().__init__(f"{status}: {message}")
        self.status, self.message, self.field = status, message, field
