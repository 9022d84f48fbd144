"""The registry, remote (the service's REST API, by URL and token) or local (a store), behind one
interface — what `coexist policies ...` drives.

Both return the same JSON-shaped values the REST API returns and raise
:class:`service.client.ServiceCallError` with the status, message and field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol

import httpx

from policy_store.entities import jsonable
from policy_store.errors import StoreError
from policy_store.store import PolicyStore
from service.client import ServiceCallError
from service.errors import from_store_error
from service.rest.registry import version_json


class Registry(Protocol):
    def environments(self) -> list[dict[str, Any]]: ...
    def versions(self, **filters: Any) -> dict[str, Any]: ...
    def version(self, ref: str) -> dict[str, Any]: ...
    def upload(self, env: str, kind: str, goal: str, weights: Path, spec: Path, *,
               metadata: dict[str, Any] | None = None, trained_against: list[str] | None = None,
               aliases: list[str] | None = None, idempotent: bool = False) -> dict[str, Any]: ...
    def download(self, ref: str) -> bytes: ...
    def deprecate(self, ref: str, reason: str) -> dict[str, Any]: ...
    def set_alias(self, policy: str, alias: str, version: int,
                  expected_version: int | None = None) -> dict[str, Any]: ...
    def delete_alias(self, policy: str, alias: str, expected_version: int | None = None) -> None: ...
    def alias_history(self, policy: str, alias: str) -> list[dict[str, Any]]: ...
    def audit(self, **filters: Any) -> dict[str, Any]: ...


class RemoteRegistry:
    """The registry of a running service."""

    def __init__(self, url: str, token: str | None, timeout: float = 60.0) -> None:
        headers = {"authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)

    def _call(self, method: str, path: str, **kwargs: Any) -> Any:
        try:
            r = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ServiceCallError("unreachable", f"cannot reach {self._http.base_url}: {exc}") from None
        if r.status_code >= 400:
            try:
                problem = r.json()
                raise ServiceCallError(r.status_code, problem.get("detail", r.text), problem.get("field"))
            except ValueError:
                raise ServiceCallError(r.status_code, r.text[:500]) from None
        if r.status_code == 204:
            return None
        return r.json() if r.headers.get("content-type", "").startswith("application/json") else r.content

    def environments(self) -> list[dict[str, Any]]:
        return list(self._call("GET", "/v1/environments")["items"])

    def versions(self, **filters: Any) -> dict[str, Any]:
        params = {k: v for k, v in filters.items() if v is not None}
        return dict(self._call("GET", "/v1/versions", params=params))

    def version(self, ref: str) -> dict[str, Any]:
        return dict(self._call("GET", f"/v1/versions/{ref}"))

    def upload(self, env: str, kind: str, goal: str, weights: Path, spec: Path, *,
               metadata: dict[str, Any] | None = None, trained_against: list[str] | None = None,
               aliases: list[str] | None = None, idempotent: bool = False) -> dict[str, Any]:
        data: dict[str, Any] = {"env": env, "kind": kind, "goal": goal,
                                "metadata": json.dumps(metadata or {}),
                                "trained_against": trained_against or [], "alias": aliases or []}
        if idempotent:
            data["idempotent"] = "true"
        files = {"weights": (weights.name, weights.read_bytes()), "spec": (spec.name, spec.read_bytes())}
        return dict(self._call("POST", "/v1/versions", data=data, files=files))

    def download(self, ref: str) -> bytes:
        return bytes(self._call("GET", f"/v1/versions/{ref}/artifact"))

    def deprecate(self, ref: str, reason: str) -> dict[str, Any]:
        return dict(self._call("POST", f"/v1/versions/{ref}/deprecate", json={"reason": reason}))

    def set_alias(self, policy: str, alias: str, version: int,
                  expected_version: int | None = None) -> dict[str, Any]:
        body = {"version": version, "expected_version": expected_version}
        return dict(self._call("PUT", f"/v1/policies/{policy}/aliases/{alias}", json=body))

    def delete_alias(self, policy: str, alias: str, expected_version: int | None = None) -> None:
        params = {} if expected_version is None else {"expected_version": expected_version}
        self._call("DELETE", f"/v1/policies/{policy}/aliases/{alias}", params=params)

    def alias_history(self, policy: str, alias: str) -> list[dict[str, Any]]:
        return list(self._call("GET", f"/v1/policies/{policy}/aliases/{alias}/history")["items"])

    def audit(self, **filters: Any) -> dict[str, Any]:
        return dict(self._call("GET", "/v1/audit", params={k: v for k, v in filters.items() if v}))


class LocalRegistry:
    """The same calls straight on a store (no service, no token: whoever can open the database)."""

    def __init__(self, store: PolicyStore, actor: str) -> None:
        self.store, self.actor = store, actor

    def _do(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except StoreError as exc:
            err = from_store_error(exc, public=False)  # an operator's own command: the whole message
            raise ServiceCallError(err.status, err.message, err.field) from None

    def environments(self) -> list[dict[str, Any]]:
        return list(jsonable(self._do(self.store.list_environments)))

    def versions(self, **filters: Any) -> dict[str, Any]:
        page = self._do(self.store.list_versions, **{k: v for k, v in filters.items() if v is not None})
        return {"items": [version_json(v) for v in page.items], "next_token": page.next_token}

    def version(self, ref: str) -> dict[str, Any]:
        return version_json(self._do(self.store.get_version, ref))

    def upload(self, env: str, kind: str, goal: str, weights: Path, spec: Path, *,
               metadata: dict[str, Any] | None = None, trained_against: list[str] | None = None,
               aliases: list[str] | None = None, idempotent: bool = False) -> dict[str, Any]:
        try:
            spec_obj = json.loads(spec.read_text())
        except ValueError:
            raise ServiceCallError(422, f"{spec} is not valid JSON", "spec") from None
        return version_json(self._do(
            self.store.register, env, kind, goal, weights.read_bytes(), spec_obj, actor=self.actor,
            metadata=metadata or {}, trained_against=trained_against or (), aliases=aliases or (),
            idempotent=idempotent))

    def download(self, ref: str) -> bytes:
        version = self._do(self.store.get_version, ref)
        return bytes(self._do(self.store.artifacts.get, version.digest))

    def deprecate(self, ref: str, reason: str) -> dict[str, Any]:
        return version_json(self._do(self.store.deprecate, ref, actor=self.actor, reason=reason))

    def set_alias(self, policy: str, alias: str, version: int,
                  expected_version: int | None = None) -> dict[str, Any]:
        return dict(jsonable(self._do(self.store.set_alias, policy, alias, version, actor=self.actor,
                                      expected_version=expected_version)))

    def delete_alias(self, policy: str, alias: str, expected_version: int | None = None) -> None:
        self._do(self.store.delete_alias, policy, alias, actor=self.actor, expected_version=expected_version)

    def alias_history(self, policy: str, alias: str) -> list[dict[str, Any]]:
        page = self._do(self.store.audit, subject_prefix=f"{policy}:{alias}", limit=1000)
        return [jsonable(e) for e in page.items if e.subject == f"{policy}:{alias}"]

    def audit(self, **filters: Any) -> dict[str, Any]:
        given = {k: v for k, v in filters.items() if v is not None}
        if "subject" in given:
            given["subject_prefix"] = given.pop("subject")
        page = self._do(self.store.audit, **given)
        return {"items": jsonable(page.items), "next_token": page.next_token}
