"""``coexist.v1.Registry``: registry reads and alias moves over gRPC — the REST registry's behaviour.

The token comes in the ``authorization`` metadata; the scopes, the store calls and the errors are
the REST routes' own (:mod:`service.auth`, :func:`service.errors.from_store_error`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import grpc

from policy_store.entities import Alias, Environment, PolicyVersion
from policy_store.errors import StoreError
from policy_store.store import PolicyStore
from service.auth import Authenticator
from service.errors import ServiceError, from_store_error
from service.grpc._generated.coexist.v1 import registry_pb2 as pb

SERVICE_NAME = "coexist.v1.Registry"


def authorization(context: grpc.aio.ServicerContext) -> str | None:
    """The ``authorization`` metadata value of a call, if any."""
    for key, value in context.invocation_metadata() or ():
        if key == "authorization":
            return str(value)
    return None


def _version(v: PolicyVersion) -> Any:
    return pb.Version(
        ref=v.ref, policy=v.policy.name, number=v.number, digest=v.digest, size_bytes=v.size_bytes,
        spec_json=json.dumps(v.spec), metadata_json=json.dumps(v.metadata), registered_by=v.registered_by,
        registered_at=v.registered_at.isoformat(), trained_against=list(v.trained_against),
        deprecated=v.deprecated, aliases=list(v.aliases))


def _alias(a: Alias) -> Any:
    return pb.Alias(policy=a.policy.name, name=a.name, version=a.version,
                    updated_at=a.updated_at.isoformat(), updated_by=a.updated_by)


def _environment(e: Environment) -> Any:
    return pb.Environment(
        name=e.name, action_count=e.action_count, goals=list(e.goals), options_json=json.dumps(e.options),
        observation_shapes={k: pb.Shape(dims=list(v)) for k, v in e.observation_shapes.items()})


class RegistryServicer:
    """Each method: check the scope, call the store, encode; errors as the REST API's."""

    def __init__(self, store: PolicyStore, auth: Authenticator) -> None:
        self.store, self.auth = store, auth

    async def _call(self, context: grpc.aio.ServicerContext, scope: str, fn: Callable[[str], Any]) -> Any:
        try:
            token = self.auth.check(authorization(context), scope)
            actor = f"token:{token.name}" if token is not None else "anonymous"
            return fn(actor)
        except StoreError as exc:
            err = from_store_error(exc)
        except ServiceError as exc:
            err = exc
        metadata = (("field", err.field),) if err.field else ()
        await context.abort(getattr(grpc.StatusCode, err.grpc_code), err.message, metadata)

    async def ListEnvironments(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return await self._call(context, "read", lambda _: pb.ListEnvironmentsResponse(
            items=[_environment(e) for e in self.store.list_environments()]))

    async def ListVersions(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        def run(_: str) -> Any:
            page = self.store.list_versions(
                env=request.env or None, kind=request.kind or None, goal=request.goal or None,
                registered_by=request.registered_by or None,
                include_deprecated=not request.exclude_deprecated, limit=request.limit or 50,
                page_token=request.page_token or None)
            return pb.ListVersionsResponse(items=[_version(v) for v in page.items],
                                           next_token=page.next_token or "")
        return await self._call(context, "read", run)

    async def GetVersion(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return await self._call(context, "read", lambda _: _version(self.store.get_version(request.ref)))

    async def ListAliases(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return await self._call(context, "read", lambda _: pb.ListAliasesResponse(
            items=[_alias(a) for a in self.store.list_aliases(request.policy or None)]))

    async def SetAlias(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        expected = request.expected_version if request.HasField("expected_version") else None
        return await self._call(context, "write", lambda actor: _alias(self.store.set_alias(
            request.policy, request.alias, request.version, actor=actor, expected_version=expected)))

    async def DeleteAlias(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        expected = request.expected_version if request.HasField("expected_version") else None

        def run(actor: str) -> Any:
            self.store.delete_alias(request.policy, request.alias, actor=actor, expected_version=expected)
            return pb.DeleteAliasResponse()
        return await self._call(context, "write", run)


def handlers(servicer: RegistryServicer) -> dict[str, grpc.RpcMethodHandler]:
    """The method handlers of the Registry service."""
    methods: dict[str, tuple[Any, Any]] = {
        "ListEnvironments": (pb.ListEnvironmentsRequest, pb.ListEnvironmentsResponse),
        "ListVersions": (pb.ListVersionsRequest, pb.ListVersionsResponse),
        "GetVersion": (pb.GetVersionRequest, pb.Version),
        "ListAliases": (pb.ListAliasesRequest, pb.ListAliasesResponse),
        "SetAlias": (pb.SetAliasRequest, pb.Alias),
        "DeleteAlias": (pb.DeleteAliasRequest, pb.DeleteAliasResponse),
    }
    return {name: grpc.unary_unary_rpc_method_handler(
        getattr(servicer, name), request_deserializer=req.FromString,
        response_serializer=resp.SerializeToString) for name, (req, resp) in methods.items()}
