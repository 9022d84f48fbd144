"""coexist.v1.Registry: the REST registry's reads and alias moves, scopes and errors, over gRPC;
and Inference calls needing an infer token when the service requires one."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import grpc
import pytest

from policy_store.store import PolicyStore
from service.auth import Authenticator
from service.engine import Engine
from service.grpc._generated.coexist.v1 import registry_pb2 as pb
from service.grpc._generated.coexist.v1 import registry_pb2_grpc as pb_grpc
from service.grpc.client import GrpcCallError, GrpcClient
from tests.service.helpers import ServerThread, toy_obs, toy_request


@pytest.fixture
def secured(engine: Engine, toy_store: PolicyStore) -> Iterator[tuple[Any, dict[str, str], str]]:
    tokens = {s: toy_store.create_token(f"g-{s}", [s], actor="admin")[1] for s in ("infer", "read", "write")}
    srv = ServerThread(engine, auth=Authenticator(toy_store, require_infer=True))
    channel = grpc.insecure_channel(srv.target)
    try:
        yield pb_grpc.RegistryStub(channel), tokens, srv.target
    finally:
        channel.close()
        srv.close()


def _md(secret: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {secret}"),)


CALLS = [
    ("ListEnvironments", pb.ListEnvironmentsRequest(), "read"),
    ("ListVersions", pb.ListVersionsRequest(env="toy", limit=2), "read"),
    ("GetVersion", pb.GetVersionRequest(ref="toy/task/red:production"), "read"),
    ("ListAliases", pb.ListAliasesRequest(policy="toy/task/red"), "read"),
    ("SetAlias", pb.SetAliasRequest(policy="toy/task/blue", alias="staging", version=1), "write"),
    ("DeleteAlias", pb.DeleteAliasRequest(policy="toy/task/green", alias="production"), "write"),
]


@pytest.mark.parametrize(("method", "request_msg", "scope"), CALLS, ids=[c[0] for c in CALLS])
def test_each_method_and_scope(secured: tuple[Any, dict[str, str], str], method: str,
                               request_msg: Any, scope: str) -> None:
    stub, tokens, _ = secured
    call = getattr(stub, method)
    for metadata in ((), _md("cx_nope")):
        with pytest.raises(grpc.RpcError) as err:
            call(request_msg, metadata=metadata, timeout=10)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert err.value.details() == "a valid bearer token is required"
    weaker = {"read": "infer", "write": "read"}[scope]
    with pytest.raises(grpc.RpcError) as err:
        call(request_msg, metadata=_md(tokens[weaker]), timeout=10)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED
    call(request_msg, metadata=_md(tokens[scope]), timeout=10)


def test_reads_match_the_store_and_alias_moves_compare_and_set(
    secured: tuple[Any, dict[str, str], str], toy_store: PolicyStore
) -> None:
    stub, tokens, _ = secured
    read, write = _md(tokens["read"]), _md(tokens["write"])
    v = stub.GetVersion(pb.GetVersionRequest(ref="toy/interaction/red@1"), metadata=read)
    want = toy_store.get_version("toy/interaction/red@1")
    assert (v.ref, v.digest, v.size_bytes, list(v.trained_against)) == (
        want.ref, want.digest, want.size_bytes, ["toy/task/red@1"])
    assert json.loads(v.spec_json) == want.spec
    envs = stub.ListEnvironments(pb.ListEnvironmentsRequest(), metadata=read).items
    assert [e.name for e in envs] == ["toy"] and list(envs[0].observation_shapes["task"].dims) == [2, 3, 3]
    first = stub.ListVersions(pb.ListVersionsRequest(limit=3), metadata=read)
    rest = stub.ListVersions(pb.ListVersionsRequest(limit=100, page_token=first.next_token), metadata=read)
    assert len(first.items) + len(rest.items) == len(toy_store.list_versions(limit=1000).items)

    moved = stub.SetAlias(pb.SetAliasRequest(policy="toy/task/red", alias="production", version=2,
                                             expected_version=1), metadata=write)
    assert moved.version == 2 and moved.updated_by == "token:g-write"
    with pytest.raises(grpc.RpcError) as err:
        stub.SetAlias(pb.SetAliasRequest(policy="toy/task/red", alias="production", version=1,
                                         expected_version=1), metadata=write)
    assert err.value.code() == grpc.StatusCode.ABORTED and "points at version 2" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stub.GetVersion(pb.GetVersionRequest(ref="toy/task/red@9"), metadata=read)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    with pytest.raises(grpc.RpcError) as err:
        stub.GetVersion(pb.GetVersionRequest(ref="toy/tusk/red"), metadata=read)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert [e.action for e in toy_store.audit(subject_prefix="toy/task/red:production").items][-2:] == [
        "alias.set", "alias.set_rejected"]


def test_inference_needs_an_infer_token_when_required(secured: tuple[Any, dict[str, str], str]) -> None:
    _, tokens, target = secured
    with GrpcClient(target, timeout=10) as anonymous, pytest.raises(GrpcCallError) as err:
        anonymous.act_request(toy_request())
    assert err.value.code == grpc.StatusCode.UNAUTHENTICATED
    channel = grpc.insecure_channel(target)
    try:
        from service.grpc._generated.coexist.v1 import inference_pb2 as ipb
        from service.grpc._generated.coexist.v1 import inference_pb2_grpc as ipb_grpc

        stub = ipb_grpc.InferenceStub(channel)
        msg = ipb.ActRequest(env="toy", goal="red", observation=[0.1] * 18, mode="task")
        assert len(stub.Act(msg, metadata=_md(tokens["infer"]), timeout=10).probs) == 5
        with pytest.raises(grpc.RpcError) as denied:
            stub.Act(msg, metadata=_md(tokens["read"]), timeout=10)
        assert denied.value.code() == grpc.StatusCode.PERMISSION_DENIED
    finally:
        channel.close()
    with GrpcClient(target, token=tokens["infer"], timeout=10) as client:
        assert len(client.act_request(toy_request()).probs) == 5
        with client.stream("toy", "red", sample=False) as episode:
            assert len(episode.step(toy_obs(0)).probs) == 5
