"""What every trainer config shares: being read from a plan's TOML table."""

from __future__ import annotations

from typing import Any, TypeVar

T = TypeVar("T")


def from_table(cls: type[T], values: dict[str, Any], section: str) -> T:
    """``cls(**values)`` for a config dataclass; unknown keys are an error naming them and ``section``."""
    known = set(cls.__dataclass_fields__)  # type: ignore[attr-defined]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {section} setting(s) {unknown}; known: {sorted(known)}")
    return cls(**values)
