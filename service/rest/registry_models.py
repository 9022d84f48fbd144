"""Response schemas of the registry API (pydantic), for its OpenAPI document.

The routes encode the store's entities with orjson (``policy_store.entities.jsonable``); these
models declare that shape, so the OpenAPI is typed. ``tests/service/test_registry_api.py``
validates every route's real answers against them (no unknown keys), so they cannot drift.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EnvironmentOut(_Out):
    """An environment's declared interface."""

    name: str
    observation_shapes: dict[str, list[int]] = Field(description="View name → its shape.")
    action_count: int
    goals: list[str]
    options: dict[str, Any]
    created_at: datetime


class EnvironmentsOut(_Out):
    items: list[EnvironmentOut]


class PoliciesOut(_Out):
    items: list[str] = Field(description="Policy names, ``env/kind[/goal]``.")


class PolicyIdOut(_Out):
    env: str
    kind: str
    goal: str


class VersionOut(_Out):
    """One immutable version: its weights' digest, spec, metadata and lineage."""

    ref: str = Field(description="``env/kind[/goal]@N``.")
    policy: str = Field(description="``env/kind[/goal]``.")
    number: int
    digest: str = Field(description="SHA-256 (hex) of the safetensors weights.")
    size_bytes: int
    spec: dict[str, Any] = Field(description="The network spec (``coexist.network/1``).")
    metadata: dict[str, Any]
    registered_by: str
    registered_at: datetime
    trained_against: list[str] = Field(description="Refs of the versions it was trained against.")
    deprecated: bool
    deprecated_at: datetime | None
    deprecation_reason: str | None
    aliases: list[str]


class VersionsPageOut(_Out):
    items: list[VersionOut]
    next_token: str | None = Field(description="Pass back as page_token for the next page; null at the end.")


class AliasOut(_Out):
    policy: PolicyIdOut
    name: str
    version: int
    updated_at: datetime
    updated_by: str
    version_deprecated: bool


class AliasesOut(_Out):
    items: list[AliasOut]


class AuditEventOut(_Out):
    id: int
    at: datetime
    actor: str
    action: str
    subject: str
    from_version: int | None
    to_version: int | None
    details: dict[str, Any]


class AuditPageOut(_Out):
    items: list[AuditEventOut]
    next_token: str | None


class TokenOut(_Out):
    """A token's public record (never its secret)."""

    id: int
    name: str
    scopes: list[str]
    created_at: datetime
    created_by: str
    revoked: bool


class TokensOut(_Out):
    items: list[TokenOut]


class TokenCreatedOut(TokenOut):
    token: str = Field(description="The secret: shown in this answer only.")
