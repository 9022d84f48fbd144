"""What the store hands to callers: frozen dataclasses, never ORM rows.

Mapping-valued fields (``spec``, ``metadata``, ...) are copies made for the caller; mutating them
changes nothing in the store.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import datetime
from enum import StrEnum
from typing import Any, Generic, TypeVar

from policy_store.errors import InvalidInputError


class PolicyKind(StrEnum):
    """What a policy is for (docs/training.md)."""

    TASK = "task"
    INTERACTION = "interaction"
    GOAL_INFERENCE = "goal_inference"
    JOINT = "joint"
    GPL = "gpl"
    """The GPL baseline (graph-based policy learning, ``trainer/gpl/``): one network, any team."""

    @classmethod
    def parse(cls, value: str) -> PolicyKind:
        """The kind named ``value``, or an InvalidInputError listing the known kinds."""
        try:
            return cls(value)
        except ValueError:
            known = ", ".join(k.value for k in cls)
            raise InvalidInputError(f"unknown policy kind {value!r}; known: {known}", "kind") from None


JOINT_GOAL_SEPARATOR = "+"
"""A joint policy's goal is its fixed combination of goals, sorted and joined with '+'."""

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_.\-]{0,62}$")


def check_name(value: str, what: str) -> str:
    """Names (environments, goals, aliases) are short lowercase identifiers safe in URLs and refs."""
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
        raise InvalidInputError(
            f"invalid {what} {value!r}: use 1-63 characters of a-z, 0-9, '_', '.', '-', "
            "starting with a letter or digit",
            what,
        )
    return value


@dataclass(frozen=True)
class Environment:
    """An environment's declared interface: the views' shapes, the action count, the goals."""

    name: str
    observation_shapes: dict[str, tuple[int, ...]]
    action_count: int
    goals: tuple[str, ...]
    options: dict[str, Any]
    created_at: datetime


@dataclass(frozen=True)
class PolicyId:
    """A policy's identity: environment, kind and goal ('' for goal-inference models)."""

    env: str
    kind: PolicyKind
    goal: str = ""

    @property
    def name(self) -> str:
        """``env/kind/goal``, or ``env/kind`` when the policy has no goal."""
        parts = [self.env, self.kind.value] + ([self.goal] if self.goal else [])
        return "/".join(parts)

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class VersionRef:
    """A reference to one version, by exact number or through an alias."""

    policy: PolicyId
    number: int | None = None
    alias: str | None = None

    def __str__(self) -> str:
        if self.number is not None:
            return f"{self.policy.name}@{self.number}"
        if self.alias is not None:
            return f"{self.policy.name}:{self.alias}"
        return self.policy.name


def parse_policy_id(text: str) -> PolicyId:
    """Parse ``env/kind[/goal]``."""
    parts = text.split("/")
    if len(parts) not in (2, 3) or not all(parts):
        raise InvalidInputError(
            f"invalid policy reference {text!r}: expected env/kind[/goal]", "policy"
        )
    goal = parts[2] if len(parts) == 3 else ""
    return PolicyId(parts[0], PolicyKind.parse(parts[1]), goal)


def parse_ref(text: str) -> VersionRef:
    """Parse ``env/kind[/goal]`` optionally followed by ``@N`` (a version) or ``:alias``."""
    if "@" in text:
        base, _, number = text.rpartition("@")
        if not number.isdigit() or not 1 <= int(number) <= 2**31 - 1:
            raise InvalidInputError(f"invalid version number in {text!r}", "version")
        return VersionRef(parse_policy_id(base), number=int(number))
    if ":" in text:
        base, _, alias = text.rpartition(":")
        return VersionRef(parse_policy_id(base), alias=check_name(alias, "alias"))
    return VersionRef(parse_policy_id(text))


@dataclass(frozen=True)
class PolicyVersion:
    """One immutable version of a policy, with its artifact's digest and its metadata."""

    policy: PolicyId
    number: int
    digest: str
    """SHA-256 (hex) of the safetensors weights file."""
    size_bytes: int
    spec: dict[str, Any]
    metadata: dict[str, Any]
    registered_by: str
    registered_at: datetime
    trained_against: tuple[str, ...] = ()
    """Lineage: refs (``env/kind/goal@N``) of the versions this one was trained against."""
    deprecated: bool = False
    deprecated_at: datetime | None = None
    deprecation_reason: str | None = None
    aliases: tuple[str, ...] = ()

    @property
    def ref(self) -> str:
        """``env/kind/goal@N``."""
        return f"{self.policy.name}@{self.number}"


@dataclass(frozen=True)
class Alias:
    """A named pointer of one policy to one of its versions."""

    policy: PolicyId
    name: str
    version: int
    updated_at: datetime
    updated_by: str
    version_deprecated: bool = False
    """Whether the version it points at is deprecated (then the alias does not resolve)."""


@dataclass(frozen=True)
class AuditEvent:
    """One change to the store: who did what, when, and from which version to which."""

    id: int
    at: datetime
    actor: str
    action: str
    subject: str
    from_version: int | None = None
    to_version: int | None = None
    details: dict[str, Any] = field(default_factory=dict)


T = TypeVar("T")


@dataclass(frozen=True)
class Page(Generic[T]):
    """One page of a listing; pass ``next_token`` back to get the next one (None at the end)."""

    items: tuple[T, ...]
    next_token: str | None


SCOPES = ("infer", "read", "write", "admin")
"""Token scopes: ``infer`` the per-step endpoints, ``read`` registry reads, ``write`` uploads,
deprecations and alias moves, ``admin`` tokens and environments. ``write`` includes ``read``;
``admin`` includes every other scope."""

IMPLIED_SCOPES = {"infer": {"infer"}, "read": {"read"}, "write": {"write", "read"},
                  "admin": set(SCOPES)}


@dataclass(frozen=True)
class Token:
    """An API token's public record (the secret itself is never stored)."""

    id: int
    name: str
    scopes: tuple[str, ...]
    created_at: datetime
    created_by: str
    revoked: bool = False

    def allows(self, scope: str) -> bool:
        """Whether this token grants ``scope`` (directly or by implication)."""
        return not self.revoked and any(scope in IMPLIED_SCOPES[s] for s in self.scopes)


def jsonable(value: Any) -> Any:
    """Entities (and what they hold) as JSON-ready values: dicts, lists, ISO timestamps."""
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, StrEnum):
        return value.value
    return value
