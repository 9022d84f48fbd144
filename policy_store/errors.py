"""Domain errors of the store. Adapters (CLI, REST, gRPC) map each class once to their own codes."""

from __future__ import annotations


class StoreError(Exception):
    """Base of every error the store raises on purpose."""


class InvalidInputError(StoreError, ValueError):
    """The caller's input is wrong (unknown goal, bad spec, weights that don't match, ...)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class NotFoundError(StoreError, LookupError):
    """An environment, policy, version or alias that does not exist."""


class AlreadyExistsError(StoreError):
    """Creating something whose name is taken with a different definition."""


class ConflictError(StoreError):
    """A compare-and-set found the state moved, or an operation clashes with the current state."""


class DeprecatedVersionError(ConflictError):
    """An alias would resolve to a deprecated version (deprecated versions load only by exact pin)."""


class ArtifactIntegrityError(StoreError):
    """A stored artifact is missing, truncated or does not hash to its recorded digest."""


class StoreNotMigratedError(StoreError):
    """The database schema is older than this code: run `coexist store upgrade`."""


class StoreUnavailableError(StoreError):
    """The database cannot be reached or failed in a way that is not the caller's fault."""
