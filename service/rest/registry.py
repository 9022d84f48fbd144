"""The registry API: environments, policies, versions (upload, download, deprecate), aliases
(compare-and-set), the audit trail and tokens — every change audited, every route scoped.

A thin adapter over :class:`policy_store.store.PolicyStore`: it parses, checks the token's scope,
calls the store, and encodes; the store's domain errors map once to HTTP statuses.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from starlette.datastructures import UploadFile

from policy_store.entities import PolicyVersion, Token, jsonable
from policy_store.store import PolicyStore
from service.auth import Authenticator
from service.errors import InvalidRequestError, PayloadTooLargeError, store_call
from service.rest.registry_models import (
    AliasesOut,
    AliasOut,
    AuditPageOut,
    EnvironmentOut,
    EnvironmentsOut,
    PoliciesOut,
    TokenCreatedOut,
    TokensOut,
    VersionOut,
    VersionsPageOut,
)

UPLOAD_FIELDS = {"env", "kind", "goal", "weights", "spec", "metadata", "trained_against", "alias",
                 "idempotent", "expected_sha256"}


def _json(value: Any, status: int = 200) -> Response:
    return Response(orjson.dumps(jsonable(value)), status_code=status, media_type="application/json")


def version_json(v: PolicyVersion) -> dict[str, Any]:
    """A version as the API shows it: its ref and policy name besides every recorded field."""
    out: dict[str, Any] = jsonable(v)
    out["ref"], out["policy"] = v.ref, v.policy.name
    return out


def _actor(token: Any) -> str:
    return f"token:{token.name}" if token is not None else "anonymous"


def _scoped(scope: str) -> Callable[[Request], Token | None]:
    """A dependency: the request's bearer token, checked for ``scope`` by the app's
    authenticator (``app.state.auth``): 401/403 problem details before the route runs; None when
    the scope needs no token."""

    def token(request: Request) -> Token | None:
        auth: Authenticator = request.app.state.auth
        return auth.require(request, scope)

    return token


Read = Annotated[Token | None, Depends(_scoped("read"))]
Write = Annotated[Token | None, Depends(_scoped("write"))]
Admin = Annotated[Token | None, Depends(_scoped("admin"))]


def registry_router(store: PolicyStore, max_upload_bytes: int) -> APIRouter:
    """The routes, bound to one store; each takes its caller's token by scope (``Read``, ``Write``,
    ``Admin``)."""
    api = APIRouter(prefix="/v1", tags=["registry"])

    @api.get("/environments", summary="List environments", response_model=EnvironmentsOut)
    def list_environments(_token: Read) -> Response:
        with store_call():
            return _json({"items": store.list_environments()})

    @api.get("/environments/{name}", summary="One environment", response_model=EnvironmentOut)
    def get_environment(_token: Read, name: str) -> Response:
        with store_call("name"):
            return _json(store.get_environment(name))

    @api.post("/environments", summary="Declare an environment (admin)", status_code=201,
              response_model=EnvironmentOut)
    async def register_environment(request: Request, token: Admin) -> Response:
        body = await _json_body(request)
        with store_call():
            env = store.register_environment(
                body.get("name", ""), body.get("observation_shapes", {}), body.get("action_count", 0),
                body.get("goals", []), body.get("options", {}), actor=_actor(token))
        return _json(env, 201)

    @api.get("/policies", summary="List policies", response_model=PoliciesOut)
    def list_policies(_token: Read, env: str | None = None, kind: str | None = None) -> Response:
        with store_call():
            return _json({"items": [p.name for p in store.list_policies(env=env, kind=kind)]})

    @api.get("/versions", summary="List versions, filtered and paginated", response_model=VersionsPageOut)
    def list_versions(
        _token: Read, env: str | None = None, kind: str | None = None, goal: str | None = None,
        registered_by: str | None = None, include_deprecated: bool = True,
        limit: int = Query(50, ge=1, le=1000), page_token: str | None = None,
    ) -> Response:
        with store_call():
            page = store.list_versions(env=env, kind=kind, goal=goal, registered_by=registered_by,
                                       include_deprecated=include_deprecated, limit=limit,
                                       page_token=page_token)
        return _json({"items": [version_json(v) for v in page.items], "next_token": page.next_token})

    @api.get("/versions/{ref:path}/artifact", summary="Download a version's safetensors weights")
    def download(_token: Read, ref: str) -> Response:
        with store_call("ref"):
            version = store.get_version(ref)
            data = store.artifacts.get(version.digest)
        return Response(data, media_type="application/octet-stream", headers={
            "etag": f'"{version.digest}"', "x-coexist-sha256": version.digest,
            "content-disposition": f'attachment; filename="{version.ref.replace("/", "_")}.safetensors"'})

    @api.post("/versions/{ref:path}/deprecate", summary="Deprecate a version (write)",
              response_model=VersionOut)
    async def deprecate(request: Request, token: Write, ref: str) -> Response:
        body = await _json_body(request, allow_empty=True)
        with store_call("ref"):
            return _json(version_json(store.deprecate(ref, actor=_actor(token),
                                                      reason=str(body.get("reason", "")))))

    @api.get("/versions/{ref:path}", summary="One version: metadata, metrics, lineage, digest",
             response_model=VersionOut)
    def get_version(_token: Read, ref: str) -> Response:
        with store_call("ref"):
            return _json(version_json(store.get_version(ref)))

    @api.post("/versions", summary="Upload a new version (write; multipart)", status_code=201,
              response_model=VersionOut)
    async def upload(request: Request, token: Write) -> Response:
        declared = request.headers.get("content-length")
        if declared is None or not declared.isdigit():
            raise InvalidRequestError("an upload needs a Content-Length", "weights")
        if int(declared) > max_upload_bytes:
            raise PayloadTooLargeError(f"the upload has {declared} bytes; the limit is {max_upload_bytes}")
        form = await request.form(max_files=2, max_fields=64, max_part_size=max_upload_bytes)
        unknown = sorted(set(form.keys()) - UPLOAD_FIELDS)
        if unknown:
            raise InvalidRequestError(f"unknown upload field(s) {unknown}", unknown[0])
        weights = await _file_bytes(form.get("weights"), "weights")
        spec = _json_field(await _text(form.get("spec"), "spec"), "spec")
        metadata = _json_field(await _text(form.get("metadata"), "metadata", "{}"), "metadata")
        if not isinstance(metadata, dict):
            raise InvalidRequestError("metadata must be a JSON object", "metadata")
        expected = form.get("expected_sha256")
        if isinstance(expected, str) and expected and hashlib.sha256(weights).hexdigest() != expected.lower():
            raise InvalidRequestError("the weights' SHA-256 differs from expected_sha256: the upload "
                                      "was damaged or is not the file meant", "expected_sha256")
        with store_call():
            version = store.register(
                str(form.get("env", "")), str(form.get("kind", "")), str(form.get("goal", "")),
                weights, spec, actor=_actor(token), metadata=metadata,
                trained_against=[str(x) for x in form.getlist("trained_against")],
                aliases=[str(x) for x in form.getlist("alias")],
                idempotent=str(form.get("idempotent", "")).lower() in ("1", "true", "yes"))
        return _json(version_json(version), 201)

    @api.get("/policies/{policy:path}/aliases", summary="A policy's aliases", response_model=AliasesOut)
    def list_aliases(_token: Read, policy: str) -> Response:
        with store_call("policy"):
            return _json({"items": store.list_aliases(policy)})

    @api.get("/policies/{policy:path}/aliases/{alias}/history", summary="Every move of an alias",
             response_model=AuditPageOut)
    def alias_history(_token: Read, policy: str, alias: str,
                      limit: int = Query(100, ge=1, le=1000), page_token: str | None = None) -> Response:
        with store_call("policy"):
            page = store.audit(subject_prefix=f"{policy}:{alias}", limit=limit, page_token=page_token)
        items = [e for e in page.items if e.subject == f"{policy}:{alias}"]
        return _json({"items": items, "next_token": page.next_token})

    @api.put("/policies/{policy:path}/aliases/{alias}", summary="Set or move an alias (write; CAS)",
             response_model=AliasOut)
    async def set_alias(request: Request, token: Write, policy: str, alias: str) -> Response:
        body = await _json_body(request)
        version, expected = body.get("version"), body.get("expected_version")
        if isinstance(version, bool) or not isinstance(version, int):
            raise InvalidRequestError("version must be a version number", "version")
        if expected is not None and (isinstance(expected, bool) or not isinstance(expected, int)):
            raise InvalidRequestError("expected_version must be a version number (0: absent)",
                                      "expected_version")
        with store_call("version"):
            return _json(store.set_alias(policy, alias, version, actor=_actor(token),
                                         expected_version=expected))

    @api.delete("/policies/{policy:path}/aliases/{alias}", summary="Delete an alias (write; CAS)",
                status_code=204)
    def delete_alias(token: Write, policy: str, alias: str,
                     expected_version: int | None = None) -> Response:
        with store_call("alias"):
            store.delete_alias(policy, alias, actor=_actor(token), expected_version=expected_version)
        return Response(status_code=204)

    @api.get("/audit", summary="The audit trail, filtered", response_model=AuditPageOut)
    def audit(_token: Read, subject: str | None = None, action: str | None = None,
              actor: str | None = None, limit: int = Query(100, ge=1, le=1000),
              page_token: str | None = None) -> Response:
        with store_call():
            page = store.audit(subject_prefix=subject, action=action, actor=actor, limit=limit,
                               page_token=page_token)
        return _json({"items": page.items, "next_token": page.next_token})

    @api.get("/tokens", summary="List tokens (admin; never their secrets)", response_model=TokensOut)
    def list_tokens(_token: Admin) -> Response:
        with store_call():
            return _json({"items": store.list_tokens()})

    @api.post("/tokens", summary="Create a token (admin); the secret is in this answer only",
              status_code=201, response_model=TokenCreatedOut)
    async def create_token(request: Request, token: Admin) -> Response:
        body = await _json_body(request)
        scopes = body.get("scopes")
        if not isinstance(scopes, list):
            raise InvalidRequestError("scopes must be a list", "scopes")
        with store_call():
            created, secret = store.create_token(str(body.get("name", "")), scopes, actor=_actor(token))
        return _json({"token": secret, **jsonable(created)}, 201)

    @api.delete("/tokens/{name}", summary="Revoke a token (admin)", status_code=204)
    def revoke_token(token: Admin, name: str) -> Response:
        with store_call("name"):
            store.revoke_token(name, actor=_actor(token))
        return Response(status_code=204)

    return api


async def _json_body(request: Request, allow_empty: bool = False) -> dict[str, Any]:
    raw = await request.body()
    if not raw and allow_empty:
        return {}
    try:
        body = json.loads(raw)
    except ValueError:
        raise InvalidRequestError("the body must be a JSON object", "body") from None
    if not isinstance(body, dict):
        raise InvalidRequestError("the body must be a JSON object", "body")
    return body


async def _file_bytes(part: Any, field: str) -> bytes:
    if isinstance(part, UploadFile):
        return await part.read()
    if isinstance(part, str) and part:
        return part.encode("latin-1")
    raise InvalidRequestError(f"{field} is required (a file part)", field)


async def _text(part: Any, field: str, default: str | None = None) -> str:
    if isinstance(part, UploadFile):
        return (await part.read()).decode("utf-8", errors="replace")
    if isinstance(part, str):
        return part
    if default is not None:
        return default
    raise InvalidRequestError(f"{field} is required", field)


def _json_field(text: str, field: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        raise InvalidRequestError(f"{field} is not valid JSON", field) from None
