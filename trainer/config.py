"""What every trainer config shares (being read from a plan's TOML table), and the alias names the
trainer and the evaluation agree on."""

from __future__ import annotations

from typing import Any, TypeVar

T = TypeVar("T")

SEED_ALIAS = "seed-{}"
"""The alias of each training seed's version of a policy: the trainer sets it on every version it
registers, and ``trainer.evaluate.alias_training_seeds`` re-points it at one plan's versions."""


def from_table(cls: type[T], values: dict[str, Any], section: str) -> T:
    """``cls(**values)`` for a config dataclass; unknown keys are an error naming them and ``section``."""
    known = set(cls.__dataclass_fields__)  # type: ignore[attr-defined]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {section} setting(s) {unknown}; known: {sorted(known)}")
    return cls(**values)


def check_ints(config: object, section: str, names: tuple[str, ...], *, low: int = 1) -> None:
    """Each named field of ``config`` is an integer (not a bool) of at least ``low`` (1 or 0); a
    ValueError names ``section.field`` otherwise."""
    kind = {1: "positive", 0: "non-negative"}[low]
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{section}.{name} must be a {kind} integer, got {value!r}")


def check_device_name(device: object) -> str:
    """``cpu``, ``cuda`` or ``cuda:N``: where a trainer's networks live; a ValueError otherwise.
    Whether such a device is present is checked where the networks are built
    (``trainer.batched.resolve_device``)."""
    if isinstance(device, str):
        kind, _, index = device.partition(":")
        if device == "cpu" or (kind == "cuda" and (not _ or index.isdigit())):
            return device
    raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
