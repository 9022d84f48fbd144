"""The store API: every public method is one transaction and returns frozen entities.

Registration writes the artifact first (content-addressed, atomic) and the index row second, in
one transaction; a registration that dies half-way leaves at most an unreferenced blob, never a
version without its artifact. Version numbers are allocated under a lock on the policy row
(PostgreSQL ``SELECT ... FOR UPDATE``; SQLite takes its database write lock up front) and the
``(policy, number)`` unique constraint backs that up with a bounded retry.

One module for one class: :class:`PolicyStore` is the store's whole API, and its methods share the
session, locking and audit helpers below it; split, a reader would lose the transaction boundaries
that are the point of the file. Rows are in ``models``, entities in ``entities``, artifacts in
``artifacts``.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import hmac
import inspect
import random
import re
import secrets
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, ParamSpec, TypeVar

import numpy as np
from sqlalchemy import Engine, Select, func, select
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session

from policy_store import db
from policy_store.artifacts import (
    ArtifactBackend,
    ArtifactIntegrityError,
    backend_from_location,
    check_finite,
    check_tensors_match_spec,
    inspect_safetensors,
    read_tensors,
    sha256,
)
from policy_store.config import StoreSettings
from policy_store.entities import (
    JOINT_GOAL_SEPARATOR,
    SCOPES,
    Alias,
    AuditEvent,
    Environment,
    Page,
    PolicyId,
    PolicyKind,
    PolicyVersion,
    Token,
    VersionRef,
    check_name,
    parse_ref,
)
from policy_store.errors import (
    AlreadyExistsError,
    ConflictError,
    DeprecatedVersionError,
    InvalidInputError,
    NotFoundError,
    StoreError,
    StoreNotMigratedError,
    StoreUnavailableError,
)
from policy_store.models import (
    AliasRow,
    AuditRow,
    EnvironmentRow,
    LineageRow,
    PolicyRow,
    TokenRow,
    VersionRow,
)
from policy_store.networks import NetworkSpec, check_against_environment, parse_spec

P = ParamSpec("P")
R = TypeVar("R")
REGISTER_RETRIES = 20
MAX_PAGE = 1000
VIEWS = ("task", "interaction", "goal_inference")
TOKEN_PREFIX = "cx_"


def _now() -> datetime:
    return datetime.now(UTC)


def _utc(value: datetime) -> datetime:
    # SQLite hands timestamps back naive; they were written in UTC.
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _utc_or_none(value: datetime | None) -> datetime | None:
    return None if value is None else _utc(value)


INT_MAX = 2**31 - 1
"""The largest integer the store's columns hold (PostgreSQL ``integer``): version numbers, limits."""

_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def check_arguments(signature: inspect.Signature, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
    """Refuse, before any query, what no database should be sent: control characters in a string
    (PostgreSQL cannot store NUL at all; names never hold them) and integers out of the columns'
    range. An InvalidInputError names the argument. Bad input must never read as an outage."""
    bound = signature.bind_partial(*args, **kwargs)
    for name, value in bound.arguments.items():
        if name != "self":
            _check_value(value, name, 0)


def _check_value(value: Any, name: str, depth: int) -> None:
    if isinstance(value, str):
        if _CONTROL.search(value):
            raise InvalidInputError(f"{name}: control characters are not allowed", name)
    elif isinstance(value, bool):
        return
    elif isinstance(value, int):
        if not -INT_MAX - 1 <= value <= INT_MAX:
            raise InvalidInputError(f"{name}: {value} is out of range (at most {INT_MAX})", name)
    elif isinstance(value, PolicyId | VersionRef):
        for part in vars(value).values():
            _check_value(part, name, depth + 1)
    elif isinstance(value, list | tuple) and depth < 2:
        for item in value:
            _check_value(item, name, depth + 1)


def _domain_errors(fn: Callable[P, R]) -> Callable[P, R]:
    """Check the arguments (:func:`check_arguments`), then turn driver and connection failures into
    StoreUnavailableError / StoreNotMigratedError, and a value the database refuses into
    InvalidInputError."""
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            check_arguments(signature, args, kwargs)
            return fn(*args, **kwargs)
        except StoreError:
            raise
        except DataError as exc:  # a value, not the connection: the caller's input
            raise InvalidInputError(f"the database refused a value: {str(exc.orig).strip()}") from None
        except OperationalError as exc:
            text = str(exc.orig)
            if "no such table" in text or ("does not exist" in text and "relation" in text):
                raise StoreNotMigratedError(
                    "the store's tables are missing: run `coexist store upgrade`"
                ) from None
            raise StoreUnavailableError(f"the database is unavailable: {text.strip()}") from None
        except IntegrityError as exc:
            raise ConflictError(f"the change clashes with the stored state: {exc.orig}") from None
        except DBAPIError as exc:
            raise StoreUnavailableError(f"database error: {str(exc.orig).strip()}") from None

    return wrapper


@dataclass(frozen=True)
class LoadedPolicy:
    """A version with its verified weights, ready to be built into a network."""

    version: PolicyVersion
    spec: NetworkSpec
    tensors: dict[str, np.ndarray]

    def build_module(self) -> Any:
        """A torch module with these weights loaded (eval mode)."""
        from policy_store.networks import build_loaded_module

        return build_loaded_module(self.spec, self.tensors)


@dataclass(frozen=True)
class VerifyReport:
    """What `verify` found: every version's artifact re-hashed and re-checked against its spec."""

    checked: int
    problems: tuple[tuple[str, str], ...]
    """(version ref, what is wrong)."""
    orphans: tuple[str, ...] = field(default=())
    """Blobs no version refers to (left by interrupted registrations; harmless)."""

    @property
    def ok(self) -> bool:
        return not self.problems


def _encode_token(last_id: int) -> str:
    return base64.urlsafe_b64encode(f"id:{last_id}".encode()).decode().rstrip("=")


def _decode_token(token: str | None) -> int:
    if not token:
        return 0
    try:
        raw = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)).decode()
        prefix, _, value = raw.partition(":")
        if prefix != "id" or not value.isdigit():
            raise ValueError
        return int(value)
    except (ValueError, UnicodeDecodeError):
        raise InvalidInputError(f"invalid page token {token!r}", "page_token") from None


class PolicyStore:
    """Versioned, immutable policies indexed in SQL, with aliases, lineage and an audit trail."""

    def __init__(self, engine: Engine, artifacts: ArtifactBackend) -> None:
        self._engine = engine
        self.artifacts = artifacts

    # -- lifecycle ---------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        database_url: str | None = None,
        artifact_root: str | None = None,
        *,
        check_schema: bool = True,
    ) -> PolicyStore:
        """Open the store named by the arguments or, where they are None, by ``COEXIST_*``."""
        settings = StoreSettings()
        url = database_url or settings.database_url
        store = cls(db.make_engine(url), backend_from_location(artifact_root or settings.artifact_root))
        if check_schema:
            store.check_schema()
        return store

    @_domain_errors
    def check_schema(self) -> None:
        """Raise StoreNotMigratedError unless the schema is at this code's head."""
        db.check_migrated(self._engine)

    @_domain_errors
    def upgrade(self) -> tuple[str | None, str]:
        """Migrate the schema to head; returns (revision before, revision after)."""
        before = db.current_revision(self._engine)
        db.upgrade(self._engine)
        return before, db.head_revision()

    def close(self) -> None:
        """Release the database connections."""
        self._engine.dispose()

    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self._engine.url.render_as_string(hide_password=True)

    # -- environments ------------------------------------------------------------------------

    @_domain_errors
    def register_environment(
        self,
        name: str,
        observation_shapes: dict[str, Sequence[int]],
        action_count: int,
        goals: Sequence[str],
        options: dict[str, Any] | None = None,
        *,
        actor: str,
    ) -> Environment:
        """Declare an environment; re-declaring it identically is a no-op, differently an error."""
        check_name(name, "environment")
        shapes = _check_shapes(observation_shapes)
        if isinstance(action_count, bool) or not isinstance(action_count, int) or action_count < 2:
            raise InvalidInputError("action_count must be an integer of at least 2", "action_count")
        goal_list = [check_name(g, "goal") for g in goals]
        if not goal_list:
            raise InvalidInputError("an environment needs at least one goal", "goals")
        if len(set(goal_list)) != len(goal_list):
            raise InvalidInputError("goals must be distinct", "goals")
        opts = dict(options or {})
        with db.transaction(self._engine, write=True) as s:
            row = s.scalar(select(EnvironmentRow).where(EnvironmentRow.name == name))
            if row is not None:
                existing = _environment(row)
                if (existing.observation_shapes, existing.action_count, existing.goals,
                        existing.options) != (shapes, action_count, tuple(goal_list), opts):
                    raise AlreadyExistsError(
                        f"environment {name!r} is already registered with a different definition"
                    )
                return existing
            row = EnvironmentRow(
                name=name,
                observation_shapes={k: list(v) for k, v in shapes.items()},
                action_count=action_count,
                goals=goal_list,
                options=opts,
                created_at=_now(),
            )
            s.add(row)
            s.flush()
            _audit(s, actor, "environment.register", name, details={"goals": len(goal_list)})
            return _environment(row)

    @_domain_errors
    def get_environment(self, name: str) -> Environment:
        """The environment named ``name``."""
        with db.transaction(self._engine, write=False) as s:
            return _environment(_env_row(s, name))

    @_domain_errors
    def list_environments(self) -> list[Environment]:
        """Every environment, by name."""
        with db.transaction(self._engine, write=False) as s:
            rows = s.scalars(select(EnvironmentRow).order_by(EnvironmentRow.name))
            return [_environment(r) for r in rows]

    # -- versions ----------------------------------------------------------------------------

    @_domain_errors
    def register(
        self,
        env: str,
        kind: str | PolicyKind,
        goal: str,
        weights: bytes,
        spec: dict[str, Any],
        *,
        actor: str,
        metadata: dict[str, Any] | None = None,
        trained_against: Iterable[str] = (),
        aliases: Iterable[str] = (),
        idempotent: bool = False,
    ) -> PolicyVersion:
        """Register a new immutable version; everything is checked before anything is written.

        With ``idempotent``, weights and spec identical to an existing version of the same
        policy return that version instead of adding one.
        """
        policy_kind = PolicyKind.parse(kind) if isinstance(kind, str) else kind
        environment = self.get_environment(env)
        goal = _check_goal(environment, policy_kind, goal)
        parsed = parse_spec(spec)
        check_against_environment(
            parsed,
            policy_kind.value,
            environment.observation_shapes,
            environment.action_count,
            len(environment.goals),
        )
        check_tensors_match_spec(inspect_safetensors(weights), parsed)
        check_finite(read_tensors(weights))
        parents = [parse_ref(r) for r in trained_against]
        if any(p.number is None for p in parents):
            raise InvalidInputError("trained_against needs exact versions (env/kind/goal@N)",
                                    "trained_against")
        alias_names = [check_name(a, "alias") for a in aliases]
        meta = dict(metadata or {})
        canonical_spec = parsed.to_json()

        digest = self.artifacts.put(weights)
        if sha256(weights) != digest:  # pragma: no cover - a backend bug, not an input error
            raise ArtifactIntegrityError("the artifact backend stored different bytes")

        last_exc: Exception | None = None
        for attempt in range(REGISTER_RETRIES):
            try:
                return self._insert_version(
                    environment, policy_kind, goal, digest, len(weights), canonical_spec, meta,
                    actor, parents, alias_names, idempotent,
                )
            except IntegrityError as exc:
                # Another writer created the policy or took the number first: try again.
                last_exc = exc
                time.sleep(random.uniform(0, 0.01 * (attempt + 1)))
        raise ConflictError(f"could not allocate a version number: {last_exc}")

    def _insert_version(
        self,
        environment: Environment,
        kind: PolicyKind,
        goal: str,
        digest: str,
        size: int,
        spec: dict[str, Any],
        metadata: dict[str, Any],
        actor: str,
        parents: list[VersionRef],
        alias_names: list[str],
        idempotent: bool,
    ) -> PolicyVersion:
        pid = PolicyId(environment.name, kind, goal)
        with db.transaction(self._engine, write=True) as s:
            env_row = _env_row(s, environment.name)
            policy = s.scalar(_policy_query(env_row.id, kind, goal).with_for_update(of=PolicyRow))
            if policy is None:
                policy = PolicyRow(environment_id=env_row.id, kind=kind.value, goal=goal,
                                   created_at=_now())
                s.add(policy)
                s.flush()
                _audit(s, actor, "policy.create", pid.name)
            if idempotent:
                same = s.scalar(
                    select(VersionRow).where(VersionRow.policy_id == policy.id,
                                             VersionRow.digest == digest)
                    .order_by(VersionRow.number)
                )
                if same is not None and same.spec == spec:
                    return _version(s, same)
            for p in parents:
                if p.policy.env != environment.name:
                    raise InvalidInputError(
                        f"trained_against {p} is in another environment", "trained_against"
                    )
            parent_rows = [_version_row(s, p) for p in parents]
            number = (s.scalar(select(func.max(VersionRow.number))
                               .where(VersionRow.policy_id == policy.id)) or 0) + 1
            row = VersionRow(
                policy_id=policy.id, number=number, digest=digest, size_bytes=size, spec=spec,
                metadata_=metadata, registered_by=actor, registered_at=_now(),
            )
            s.add(row)
            s.flush()
            for parent in parent_rows:
                s.add(LineageRow(version_id=row.id, parent_version_id=parent.id,
                                 relation="trained_against"))
            _audit(s, actor, "version.register", f"{pid.name}@{number}", to_version=number,
                   details={"digest": digest, "size_bytes": size,
                            "trained_against": [str(p) for p in parents]})
            for name in alias_names:
                self._move_alias(s, policy, pid, name, row, actor, expected=None)
            s.flush()
            return _version(s, row)

    @_domain_errors
    def get_version(self, ref: str | VersionRef) -> PolicyVersion:
        """A version by exact number (``@N``), by alias (``:alias``), or the latest one."""
        vref = parse_ref(ref) if isinstance(ref, str) else ref
        with db.transaction(self._engine, write=False) as s:
            return _version(s, _version_row(s, vref))

    @_domain_errors
    def resolve(self, policy: str | PolicyId, alias: str) -> PolicyVersion:
        """The version ``alias`` points at; DeprecatedVersionError if that one is deprecated."""
        pid = _as_policy_id(policy)
        with db.transaction(self._engine, write=False) as s:
            return _version(s, _version_row(s, VersionRef(pid, alias=check_name(alias, "alias"))))

    @_domain_errors
    def list_versions(
        self,
        *,
        env: str | None = None,
        kind: str | None = None,
        goal: str | None = None,
        registered_by: str | None = None,
        include_deprecated: bool = True,
        limit: int = 50,
        page_token: str | None = None,
    ) -> Page[PolicyVersion]:
        """Versions in registration order, filtered, one page at a time."""
        if not 1 <= limit <= MAX_PAGE:
            raise InvalidInputError(f"limit must be between 1 and {MAX_PAGE}", "limit")
        after = _decode_token(page_token)
        q = (
            select(VersionRow, EnvironmentRow.name, PolicyRow.kind, PolicyRow.goal)
            .join(PolicyRow, VersionRow.policy_id == PolicyRow.id)
            .join(EnvironmentRow, PolicyRow.environment_id == EnvironmentRow.id)
            .where(VersionRow.id > after)
        )
        if env is not None:
            q = q.where(EnvironmentRow.name == env)
        if kind is not None:
            q = q.where(PolicyRow.kind == PolicyKind.parse(kind).value)
        if goal is not None:
            q = q.where(PolicyRow.goal == goal)
        if registered_by is not None:
            q = q.where(VersionRow.registered_by == registered_by)
        if not include_deprecated:
            q = q.where(VersionRow.deprecated_at.is_(None))
        q = q.order_by(VersionRow.id).limit(limit + 1)
        with db.transaction(self._engine, write=False) as s:
            found = list(s.execute(q))
            more = len(found) > limit
            found = found[:limit]
            rows = [r for r, *_ in found]
            names = {r.policy_id: PolicyId(e, PolicyKind(k), g) for r, e, k, g in found}
            items = _versions(s, rows, names)
            token = _encode_token(rows[-1].id) if more else None
            return Page(tuple(items), token)

    @_domain_errors
    def list_policies(self, *, env: str | None = None, kind: str | None = None) -> list[PolicyId]:
        """Every policy, optionally of one environment or kind."""
        q = select(PolicyRow).join(EnvironmentRow)
        if env is not None:
            q = q.where(EnvironmentRow.name == env)
        if kind is not None:
            q = q.where(PolicyRow.kind == PolicyKind.parse(kind).value)
        q = q.order_by(EnvironmentRow.name, PolicyRow.kind, PolicyRow.goal)
        with db.transaction(self._engine, write=False) as s:
            rows = list(s.scalars(q))
            names = _policy_ids(s, [r.id for r in rows])
            return [names[r.id] for r in rows]

    @_domain_errors
    def deprecate(self, ref: str | VersionRef, *, actor: str, reason: str = "") -> PolicyVersion:
        """Mark a version deprecated: still loadable by exact pin, never resolved by an alias."""
        vref = parse_ref(ref) if isinstance(ref, str) else ref
        if vref.number is None:
            raise InvalidInputError("deprecate needs an exact version (env/kind/goal@N)", "version")
        with db.transaction(self._engine, write=True) as s:
            row = _version_row(s, vref)
            if row.deprecated_at is None:
                row.deprecated_at = _now()
                row.deprecated_by = actor
                row.deprecation_reason = reason or None
                pointing = [a.name for a in s.scalars(
                    select(AliasRow).where(AliasRow.version_id == row.id))]
                _audit(s, actor, "version.deprecate", str(vref), to_version=row.number,
                       details={"reason": reason, "aliases_now_unresolvable": pointing})
                s.flush()
            return _version(s, row)

    # -- aliases -----------------------------------------------------------------------------

    @_domain_errors
    def set_alias(
        self,
        policy: str | PolicyId,
        alias: str,
        version: int,
        *,
        actor: str,
        expected_version: int | None = None,
    ) -> Alias:
        """Point ``alias`` at ``version``, creating or moving it.

        ``expected_version`` makes it a compare-and-set: the alias must currently point at that
        version (0: must not exist yet), or ConflictError is raised and the attempt is audited.
        The version's artifact is verified first (as a load would): one that fails is a
        ConflictError, audited, and the alias stays where it was, since every replica following
        it would lose the policy.
        """
        pid = _as_policy_id(policy)
        check_name(alias, "alias")
        try:
            target = self.get_version(VersionRef(pid, number=version))
            try:
                self.load_version(target)
            except ArtifactIntegrityError as exc:
                raise ConflictError(f"{exc}; the alias {pid.name}:{alias} was not moved") from None
            with db.transaction(self._engine, write=True) as s:
                prow = _policy_row(s, pid, lock=True)
                vrow = _version_row(s, VersionRef(pid, number=version))
                return self._move_alias(s, prow, pid, alias, vrow, actor, expected_version)
        except ConflictError as exc:
            self._audit_rejected(actor, "alias.set_rejected", pid, alias, version, str(exc))
            raise

    def _move_alias(
        self,
        s: Session,
        prow: PolicyRow,
        pid: PolicyId,
        alias: str,
        vrow: VersionRow,
        actor: str,
        expected: int | None,
    ) -> Alias:
        if vrow.deprecated_at is not None:
            raise DeprecatedVersionError(
                f"{pid.name}@{vrow.number} is deprecated: an alias may not point at it"
            )
        current = s.scalar(
            select(AliasRow).where(AliasRow.policy_id == prow.id, AliasRow.name == alias)
        )
        current_number = _number_of(s, current.version_id) if current is not None else None
        _check_expected(pid, alias, current_number, expected)
        now = _now()
        if current is None:
            current = AliasRow(policy_id=prow.id, name=alias, version_id=vrow.id, updated_at=now,
                               updated_by=actor)
            s.add(current)
        else:
            current.version_id = vrow.id
            current.updated_at = now
            current.updated_by = actor
        s.flush()
        _audit(s, actor, "alias.set", f"{pid.name}:{alias}", from_version=current_number,
               to_version=vrow.number)
        return Alias(pid, alias, vrow.number, now, actor)

    @_domain_errors
    def delete_alias(
        self, policy: str | PolicyId, alias: str, *, actor: str, expected_version: int | None = None
    ) -> None:
        """Remove ``alias`` (compare-and-set with ``expected_version`` as in set_alias)."""
        pid = _as_policy_id(policy)
        try:
            with db.transaction(self._engine, write=True) as s:
                prow = _policy_row(s, pid, lock=True)
                row = s.scalar(
                    select(AliasRow).where(AliasRow.policy_id == prow.id, AliasRow.name == alias)
                )
                if row is None:
                    raise NotFoundError(f"{pid.name} has no alias {alias!r}")
                number = _number_of(s, row.version_id)
                _check_expected(pid, alias, number, expected_version)
                s.delete(row)
                _audit(s, actor, "alias.delete", f"{pid.name}:{alias}", from_version=number)
        except ConflictError as exc:
            self._audit_rejected(actor, "alias.delete_rejected", pid, alias, None, str(exc))
            raise

    @_domain_errors
    def list_aliases(self, policy: str | PolicyId | None = None) -> list[Alias]:
        """The aliases of one policy, or of every policy."""
        q = select(AliasRow, PolicyRow, VersionRow.number, VersionRow.deprecated_at).join(
            PolicyRow, AliasRow.policy_id == PolicyRow.id
        ).join(VersionRow, AliasRow.version_id == VersionRow.id)
        with db.transaction(self._engine, write=False) as s:
            if policy is not None:
                q = q.where(PolicyRow.id == _policy_row(s, _as_policy_id(policy)).id)
            found = list(s.execute(q.order_by(AliasRow.id)))
            names = _policy_ids(s, [prow.id for _, prow, _, _ in found])
            return [Alias(names[prow.id], arow.name, number, _utc(arow.updated_at), arow.updated_by,
                          deprecated is not None)
                    for arow, prow, number, deprecated in found]

    # -- audit -------------------------------------------------------------------------------

    @_domain_errors
    def audit(
        self,
        *,
        subject_prefix: str | None = None,
        action: str | None = None,
        actor: str | None = None,
        limit: int = 100,
        page_token: str | None = None,
    ) -> Page[AuditEvent]:
        """The audit trail, oldest first, filtered, one page at a time."""
        if not 1 <= limit <= MAX_PAGE:
            raise InvalidInputError(f"limit must be between 1 and {MAX_PAGE}", "limit")
        q = select(AuditRow).where(AuditRow.id > _decode_token(page_token))
        if subject_prefix:
            q = q.where(AuditRow.subject.startswith(subject_prefix, autoescape=True))
        if action:
            q = q.where(AuditRow.action == action)
        if actor:
            q = q.where(AuditRow.actor == actor)
        with db.transaction(self._engine, write=False) as s:
            rows = list(s.scalars(q.order_by(AuditRow.id).limit(limit + 1)))
            more = len(rows) > limit
            rows = rows[:limit]
            items = tuple(
                AuditEvent(r.id, _utc(r.at), r.actor, r.action, r.subject,
                           r.from_version, r.to_version, dict(r.details))
                for r in rows
            )
            return Page(items, _encode_token(rows[-1].id) if more else None)

    def _audit_rejected(
        self, actor: str, action: str, pid: PolicyId, alias: str, version: int | None, why: str
    ) -> None:
        # Failed attempts are part of the trail too (two operators promoting at once).
        try:
            with db.transaction(self._engine, write=True) as s:
                _audit(s, actor, action, f"{pid.name}:{alias}", to_version=version,
                       details={"reason": why})
        except (OperationalError, DBAPIError):
            pass

    # -- artifacts ---------------------------------------------------------------------------

    def load(self, ref: str | VersionRef) -> LoadedPolicy:
        """A version with its weights read, hash-verified and checked against its spec."""
        version = self.get_version(ref)
        return self.load_version(version)

    def load_version(self, version: PolicyVersion) -> LoadedPolicy:
        """Read and verify the artifact of an already looked-up version."""
        try:
            data = self.artifacts.get(version.digest)
            if len(data) != version.size_bytes:
                raise ArtifactIntegrityError(
                    f"has {len(data)} bytes, the index recorded {version.size_bytes}"
                )
            spec = parse_spec(version.spec)
            check_tensors_match_spec(inspect_safetensors(data), spec)
            tensors = read_tensors(data)
        except (ArtifactIntegrityError, InvalidInputError) as exc:
            raise ArtifactIntegrityError(
                f"artifact of {version.ref} (sha256 {version.digest[:12]}…) failed "
                f"verification: {exc}"
            ) from None
        return LoadedPolicy(version, spec, tensors)

    @_domain_errors
    def verify(self, *, find_orphans: bool = True) -> VerifyReport:
        """Re-hash every version's artifact and re-check it against its spec."""
        with db.transaction(self._engine, write=False) as s:
            rows = list(s.scalars(select(VersionRow).order_by(VersionRow.id)))
            versions = _versions(s, rows)
        problems = []
        for v in versions:
            try:
                self.load_version(v)
            except ArtifactIntegrityError as exc:
                problems.append((v.ref, str(exc)))
        orphans: tuple[str, ...] = ()
        if find_orphans:
            known = {v.digest for v in versions}
            orphans = tuple(d for d in self.artifacts.digests() if d not in known)
        return VerifyReport(len(versions), tuple(problems), orphans)


    # -- tokens ------------------------------------------------------------------------------

    @_domain_errors
    def create_token(self, name: str, scopes: Sequence[str], *, actor: str) -> tuple[Token, str]:
        """A new random token with ``scopes``; returns its record and the secret, shown only now."""
        check_name(name, "token name")
        wanted = tuple(dict.fromkeys(scopes))
        if not wanted or any(sc not in SCOPES for sc in wanted):
            raise InvalidInputError(f"scopes must be a non-empty subset of {', '.join(SCOPES)}", "scopes")
        secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
        with db.transaction(self._engine, write=True) as s:
            if s.scalar(select(TokenRow).where(TokenRow.name == name)) is not None:
                raise AlreadyExistsError(f"a token named {name!r} exists")
            row = TokenRow(name=name, token_hash=_token_hash(secret), scopes=list(wanted),
                           created_at=_now(), created_by=actor)
            s.add(row)
            s.flush()
            _audit(s, actor, "token.create", f"token:{name}", details={"scopes": list(wanted)})
            return _token(row), secret

    @_domain_errors
    def list_tokens(self) -> list[Token]:
        """Every token's public record, revoked ones included."""
        with db.transaction(self._engine, write=False) as s:
            return [_token(r) for r in s.scalars(select(TokenRow).order_by(TokenRow.id))]

    @_domain_errors
    def revoke_token(self, name: str, *, actor: str) -> Token:
        """Revoke a token by name; it stops authenticating at once."""
        with db.transaction(self._engine, write=True) as s:
            row = s.scalar(select(TokenRow).where(TokenRow.name == name))
            if row is None:
                raise NotFoundError(f"no token named {name!r}")
            if row.revoked_at is None:
                row.revoked_at = _now()
                _audit(s, actor, "token.revoke", f"token:{name}")
            s.flush()
            return _token(row)

    @_domain_errors
    def authenticate(self, secret: str) -> Token | None:
        """The live token whose secret this is, or None — never saying which part failed."""
        if not isinstance(secret, str) or not secret.startswith(TOKEN_PREFIX) or len(secret) > 256:
            return None
        digest = _token_hash(secret)
        with db.transaction(self._engine, write=False) as s:
            row = s.scalar(select(TokenRow).where(TokenRow.token_hash == digest))
            # The lookup is by hash; compare_digest keeps the final check constant-time.
            if row is None or not hmac.compare_digest(row.token_hash, digest) or row.revoked_at:
                return None
            return _token(row)


# -- helpers (module-private; each works inside a caller's transaction) ------------------------


def _check_shapes(shapes: dict[str, Sequence[int]]) -> dict[str, tuple[int, ...]]:
    if not isinstance(shapes, dict):
        raise InvalidInputError("observation_shapes must map views to shapes", "observation_shapes")
    missing = [v for v in VIEWS if v not in shapes]
    unknown = [v for v in shapes if v not in VIEWS]
    if missing or unknown:
        raise InvalidInputError(
            f"observation_shapes needs exactly the views {list(VIEWS)}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unknown {unknown}" if unknown else ""),
            "observation_shapes",
        )
    out = {}
    for view in VIEWS:
        shape = shapes[view]
        if (not isinstance(shape, list | tuple) or not shape
                or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0
                           for d in shape)):
            raise InvalidInputError(
                f"observation_shapes[{view!r}] must be a list of positive integers",
                "observation_shapes",
            )
        out[view] = tuple(shape)
    return out


def _check_goal(env: Environment, kind: PolicyKind, goal: str) -> str:
    goal = goal or ""
    if kind is PolicyKind.GOAL_INFERENCE:
        if goal:
            raise InvalidInputError("a goal_inference model has no goal", "goal")
        return ""
    if not goal:
        raise InvalidInputError(f"a {kind.value} policy needs a goal", "goal")
    parts = goal.split(JOINT_GOAL_SEPARATOR) if kind is PolicyKind.JOINT else [goal]
    if kind is not PolicyKind.JOINT and JOINT_GOAL_SEPARATOR in goal:
        raise InvalidInputError(f"only joint policies combine goals with {JOINT_GOAL_SEPARATOR!r}",
                                "goal")
    for part in parts:
        if part not in env.goals:
            raise InvalidInputError(
                f"unknown goal {part!r} for environment {env.name!r}; known: "
                + ", ".join(env.goals),
                "goal",
            )
    return goal


def _check_expected(pid: PolicyId, alias: str, current: int | None, expected: int | None) -> None:
    if expected is None:
        return
    if (current or 0) != expected:
        now = f"points at version {current}" if current is not None else "does not exist"
        want = f"version {expected}" if expected else "absent"
        raise ConflictError(f"alias {pid.name}:{alias} {now}, the caller expected {want}")


def _as_policy_id(policy: str | PolicyId) -> PolicyId:
    if isinstance(policy, PolicyId):
        return policy
    ref = parse_ref(policy)
    if ref.number is not None or ref.alias is not None:
        raise InvalidInputError(f"expected a policy (env/kind/goal), got {policy!r}", "policy")
    return ref.policy


def _env_row(s: Session, name: str) -> EnvironmentRow:
    row = s.scalar(select(EnvironmentRow).where(EnvironmentRow.name == name))
    if row is None:
        raise NotFoundError(f"unknown environment {name!r}")
    return row


def _policy_query(env_id: int, kind: PolicyKind, goal: str) -> Select[PolicyRow]:
    return select(PolicyRow).where(
        PolicyRow.environment_id == env_id, PolicyRow.kind == kind.value, PolicyRow.goal == goal
    )


def _policy_row(s: Session, pid: PolicyId, lock: bool = False) -> PolicyRow:
    env = _env_row(s, pid.env)
    q = _policy_query(env.id, pid.kind, pid.goal)
    row = s.scalar(q.with_for_update(of=PolicyRow) if lock else q)
    if row is None:
        raise NotFoundError(f"unknown policy {pid.name}")
    return row


def _version_row(s: Session, ref: VersionRef) -> VersionRow:
    """The row ``ref`` names; through an alias, never a deprecated one."""
    prow = _policy_row(s, ref.policy)
    if ref.number is not None:
        row = s.scalar(select(VersionRow).where(VersionRow.policy_id == prow.id,
                                                VersionRow.number == ref.number))
        if row is None:
            raise NotFoundError(f"unknown version {ref}")
        return row
    if ref.alias is not None:
        alias = s.scalar(select(AliasRow).where(AliasRow.policy_id == prow.id,
                                                AliasRow.name == ref.alias))
        if alias is None:
            raise NotFoundError(f"{ref.policy.name} has no alias {ref.alias!r}")
        row = s.get_one(VersionRow, alias.version_id)
        if row.deprecated_at is not None:
            raise DeprecatedVersionError(
                f"alias {ref} points at {ref.policy.name}@{row.number}, which is deprecated; "
                "pin it exactly to load it, or move the alias"
            )
        return row
    row = s.scalar(select(VersionRow).where(VersionRow.policy_id == prow.id)
                   .order_by(VersionRow.number.desc()).limit(1))
    if row is None:
        raise NotFoundError(f"{ref.policy.name} has no versions")
    return row


def _number_of(s: Session, version_id: int) -> int:
    return s.get_one(VersionRow, version_id).number


def _audit(
    s: Session,
    actor: str,
    action: str,
    subject: str,
    *,
    from_version: int | None = None,
    to_version: int | None = None,
    details: dict[str, Any] | None = None,
) -> None:
    s.add(AuditRow(at=_now(), actor=actor, action=action, subject=subject,
                   from_version=from_version, to_version=to_version, details=details or {}))


def _token_hash(secret: str) -> str:
    # Tokens carry 256 random bits: a plain SHA-256 cannot be brute-forced, no slow KDF needed.
    return hashlib.sha256(secret.encode()).hexdigest()


def _token(row: TokenRow) -> Token:
    return Token(row.id, row.name, tuple(row.scopes), _utc(row.created_at), row.created_by,
                 row.revoked_at is not None)


def _environment(row: EnvironmentRow) -> Environment:
    return Environment(
        name=row.name,
        observation_shapes={k: tuple(v) for k, v in row.observation_shapes.items()},
        action_count=row.action_count,
        goals=tuple(row.goals),
        options=dict(row.options),
        created_at=_utc(row.created_at),
    )


def _policy_ids(s: Session, ids: Iterable[int]) -> dict[int, PolicyId]:
    """PolicyIds for policy row ids, in one query that reads no JSON columns."""
    wanted = set(ids)
    if not wanted:
        return {}
    rows = s.execute(
        select(PolicyRow.id, EnvironmentRow.name, PolicyRow.kind, PolicyRow.goal)
        .join(EnvironmentRow, PolicyRow.environment_id == EnvironmentRow.id)
        .where(PolicyRow.id.in_(wanted))
    )
    return {pid: PolicyId(env, PolicyKind(kind), goal) for pid, env, kind, goal in rows}


def _version(s: Session, row: VersionRow) -> PolicyVersion:
    return _versions(s, [row])[0]


def _versions(
    s: Session, rows: list[VersionRow], names: dict[int, PolicyId] | None = None
) -> list[PolicyVersion]:
    """Entities for rows; names (unless given), lineage and aliases in one query each per page."""
    if not rows:
        return []
    ids = [r.id for r in rows]
    if names is None:
        names = _policy_ids(s, [r.policy_id for r in rows])
    parents: dict[int, list[str]] = {}
    for child_id, env, kind, goal, number in s.execute(
        select(LineageRow.version_id, EnvironmentRow.name, PolicyRow.kind, PolicyRow.goal,
               VersionRow.number)
        .join(VersionRow, LineageRow.parent_version_id == VersionRow.id)
        .join(PolicyRow, VersionRow.policy_id == PolicyRow.id)
        .join(EnvironmentRow, PolicyRow.environment_id == EnvironmentRow.id)
        .where(LineageRow.version_id.in_(ids))
        .order_by(LineageRow.id)
    ):
        parents.setdefault(child_id, []).append(f"{PolicyId(env, PolicyKind(kind), goal).name}@{number}")
    aliases: dict[int, list[str]] = {}
    for version_id, name in s.execute(
        select(AliasRow.version_id, AliasRow.name).where(AliasRow.version_id.in_(ids))
        .order_by(AliasRow.name)
    ):
        aliases.setdefault(version_id, []).append(name)
    return [
        PolicyVersion(
            policy=names[r.policy_id],
            number=r.number,
            digest=r.digest,
            size_bytes=r.size_bytes,
            spec=dict(r.spec),
            metadata=dict(r.metadata_),
            registered_by=r.registered_by,
            registered_at=_utc(r.registered_at),
            trained_against=tuple(parents.get(r.id, ())),
            deprecated=r.deprecated_at is not None,
            deprecated_at=_utc_or_none(r.deprecated_at),
            deprecation_reason=r.deprecation_reason,
            aliases=tuple(aliases.get(r.id, ())),
        )
        for r in rows
    ]
