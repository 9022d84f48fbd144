"""The gRPC adapter: the engine's answers and errors over a real grpc.aio server on loopback."""

from __future__ import annotations

import filecmp
import shutil
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

from service.client import ServiceCallError
from service.engine import Engine
from service.errors import ServiceError
from service.grpc import server as grpc_server
from service.grpc.client import GrpcCallError, GrpcClient, StreamAgent
from service.schema import ActRequest, ActResponse, OtherAgent
from tests.service.helpers import BAD_REQUESTS, MAX_MESSAGE, ServerThread
from tests.service.helpers import toy_obs as _obs
from tests.service.helpers import toy_request as _request

ROOT = Path(__file__).resolve().parents[2]
GENERATED = ROOT / "service" / "grpc" / "_generated"


@pytest.fixture
def served(engine: Engine) -> Iterator[ServerThread]:
    srv = ServerThread(engine)
    yield srv
    srv.close()


@pytest.fixture
def client(served: ServerThread) -> Iterator[GrpcClient]:
    with GrpcClient(served.target, timeout=10) as c:
        yield c


def assert_same(got: ActResponse, want: ActResponse) -> None:
    np.testing.assert_allclose(got.probs, want.probs, atol=1e-6)
    assert got.action == want.action
    assert got.task_weight == pytest.approx(want.task_weight, abs=1e-6)
    assert got.versions == want.versions
    assert [o.id for o in got.others] == [o.id for o in want.others]
    for g, w in zip(got.others, want.others, strict=True):
        assert g.goal_probs == pytest.approx(w.goal_probs, abs=1e-6)
        assert g.weights == pytest.approx(w.weights, abs=1e-6)
    assert got.skipped_goals == want.skipped_goals
    if want.task_probs is None:
        assert got.task_probs is None and got.interaction_probs is None
    else:
        np.testing.assert_allclose(got.task_probs, want.task_probs, atol=1e-6)  # type: ignore[arg-type]
        assert got.interaction_probs is not None and want.interaction_probs is not None
        assert got.interaction_probs.keys() == want.interaction_probs.keys()
        for agent, by_goal in want.interaction_probs.items():
            for goal, probs in by_goal.items():
                np.testing.assert_allclose(got.interaction_probs[agent][goal], probs, atol=1e-6)


# -- unary ------------------------------------------------------------------------------------


@pytest.mark.parametrize("changes", [
    {"explain": True},
    {"mode": "equal", "sample": True, "seed": 3},
    {"others": []},
    {"others": [OtherAgent("a", _obs(1), goal="green")], "versions": {"task": 2}},
    {"mode": "task", "versions": {"interaction": {"blue": 1}, "goal_inference": 1}},
])
def test_act_equals_the_engine(engine: Engine, client: GrpcClient, changes: dict[str, Any]) -> None:
    req = _request(**changes)
    got = client.act_request(req)
    assert_same(got, engine.act(req))
    assert sum(got.probs) == pytest.approx(1.0)
    assert_same(client.act(req.env, req.goal, req.observation, req.others, mode=req.mode,
                           sample=req.sample, seed=req.seed, versions=req.versions,
                           explain=req.explain), got)


def test_act_batch_answers_in_order_and_names_a_bad_item(engine: Engine, client: GrpcClient) -> None:
    reqs = [_request(goal=g, observation=_obs(40 + i)) for i, g in enumerate(["blue", "red", "green"])]
    got = client.act_batch(reqs)
    assert [r.versions["task"] for r in got] == [f"toy/task/{g}@1" for g in ("blue", "red", "green")]
    for g, r in zip(got, reqs, strict=True):
        assert_same(g, engine.act(r))
    with pytest.raises(GrpcCallError) as err:
        client.act_batch([reqs[0], _request(goal="purple")])
    assert err.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.message.startswith("requests[1]: unknown goal 'purple'")
    assert err.value.field == "requests[1].goal"


@pytest.mark.parametrize("changes", [case[0] for case in BAD_REQUESTS])
def test_bad_requests_give_the_engines_code_message_and_field(
    engine: Engine, client: GrpcClient, changes: dict[str, Any]
) -> None:
    req = _request(**changes)
    with pytest.raises(ServiceError) as want:
        engine.act(req)
    with pytest.raises(GrpcCallError) as got:
        client.act_request(req)
    assert got.value.code is getattr(grpc.StatusCode, want.value.grpc_code)
    assert isinstance(got.value, ServiceCallError) and got.value.status == want.value.grpc_code
    assert got.value.message == want.value.message
    assert got.value.field == want.value.field


def test_malformed_bytes_are_invalid_argument_and_the_server_keeps_serving(
    served: ServerThread, client: GrpcClient
) -> None:
    raw_act = client.channel.unary_unary("/coexist.v1.Inference/Act")  # bytes in, bytes out
    for garbage in (b"\x1a\xff\xff\xff\xff\x0f", b"\x0a\x02\xc3\x28", b"\xff" * 32):
        with pytest.raises(grpc.RpcError) as err:
            raw_act(garbage, timeout=5)
        assert err.value.code() is grpc.StatusCode.INVALID_ARGUMENT  # type: ignore[attr-defined]
        assert "malformed protobuf" in err.value.details()  # type: ignore[attr-defined]
    raw_stream = client.channel.stream_stream("/coexist.v1.Inference/ActStream")
    with pytest.raises(grpc.RpcError) as err:
        list(raw_stream(iter([b"\xff" * 8]), timeout=5))
    assert err.value.code() is grpc.StatusCode.INVALID_ARGUMENT  # type: ignore[attr-defined]
    assert client.act_request(_request()).probs


def test_a_message_over_the_limit_is_resource_exhausted(client: GrpcClient) -> None:
    with pytest.raises(GrpcCallError) as err:
        client.act_request(_request(observation=[0.5] * (MAX_MESSAGE // 4 + 1)))
    assert err.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert client.act_request(_request()).probs


# -- streams ----------------------------------------------------------------------------------


def _episode(presence: Sequence[Sequence[str]], seed: int | None = None
             ) -> list[tuple[list[float], list[StreamAgent]]]:
    """Steps of an episode: the focal observation and the others present, current views only."""
    steps = []
    for t, ids in enumerate(presence):
        others = [StreamAgent(i, _obs(100 * t + k), own_observation=_obs(100 * t + 50 + k))
                  for k, i in enumerate(ids)]
        steps.append((_obs(1000 + t), others))
    return steps


def _with_histories(steps: list[tuple[list[float], list[StreamAgent]]], seed: int | None,
                    ) -> list[ActRequest]:
    """The unary requests a stream stands for: each other's last 3 own views, padded with the oldest."""
    out, kept = [], {}
    for t, (obs, others) in enumerate(steps):
        kept = {o.id: kept.get(o.id, deque(maxlen=3)) for o in others}  # the absent have left
        agents = []
        for o in others:
            kept[o.id].append(o.own_observation)
            h = list(kept[o.id])
            agents.append(OtherAgent(o.id, o.observation, history=[h[0]] * (3 - len(h)) + h))
        out.append(_request(observation=obs, others=agents, sample=seed is not None,
                            seed=None if seed is None else grpc_server.stream_seed(seed, t),
                            explain=True))
    return out


def _run_stream(client: GrpcClient, steps: list[Any], seed: int | None) -> list[ActResponse]:
    with client.stream("toy", "red", sample=seed is not None, seed=seed, explain=True) as episode:
        return [episode.step(obs, others) for obs, others in steps]


def test_a_stream_keeps_histories_and_equals_unary_calls_with_them(
    engine: Engine, client: GrpcClient
) -> None:
    presence = [["a", "b"]] * 6
    steps = _episode(presence)
    got = _run_stream(client, steps, seed=None)
    for g, req in zip(got, _with_histories(steps, None), strict=True):
        assert_same(g, engine.act(req))
    # the history matters: step 4's answer is not what the first step's padding would give
    fresh = engine.act(_with_histories(steps[4:], None)[0])
    assert got[4].others[0].goal_probs != pytest.approx(fresh.others[0].goal_probs, abs=1e-6)


def test_agents_leave_and_arrive_mid_stream_and_known_goals_mix_in(
    engine: Engine, client: GrpcClient
) -> None:
    presence = [["a", "b"], ["a", "b"], ["b", "c"], ["b", "c", "a"], ["a", "c"], ["c"]]
    steps = _episode(presence)
    got = _run_stream(client, steps, seed=None)
    for g, req in zip(got, _with_histories(steps, None), strict=True):
        assert_same(g, engine.act(req))
    assert [o.id for o in got[3].others] == ["b", "c", "a"]
    # a known goal instead of inference, the others still inferred
    with client.stream("toy", "red", sample=False) as episode:
        answer = episode.step(_obs(0), [StreamAgent("a", _obs(1), goal="blue"),
                                        StreamAgent("b", _obs(2), own_observation=_obs(3))])
    assert answer.others[0].goal_probs == {"red": 0.0, "green": 0.0, "blue": 1.0}
    assert answer.versions["goal_inference"] == "toy/goal_inference@1"


def test_a_seeded_stream_replays_identically(engine: Engine, client: GrpcClient) -> None:
    steps = _episode([["a", "b"]] * 12)
    first = [r.action for r in _run_stream(client, steps, seed=5)]
    assert [r.action for r in _run_stream(client, steps, seed=5)] == first
    assert [r.action for r in _run_stream(client, steps, seed=6)] != first
    assert [engine.act(r).action for r in _with_histories(steps, 5)] == first


def test_a_bad_stream_message_names_the_step_and_field(client: GrpcClient) -> None:
    steps = _episode([["a"]] * 3)
    with client.stream("toy", "red") as episode:
        episode.step(*steps[0])
        with pytest.raises(GrpcCallError) as err:
            episode.step(_obs(9), [StreamAgent("a", _obs(1), own_observation=_obs(2, 5))])
    assert err.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.message == ("steps[1]: others[0].own_observation: expected 18 values "
                                 "(2×3×3, flat row-major), got 5")
    assert err.value.field == "steps[1].others[0].own_observation"
    with client.stream("nowhere", "red") as episode, pytest.raises(GrpcCallError) as err:
        episode.step(*steps[0])
    assert err.value.code is grpc.StatusCode.NOT_FOUND and err.value.field == "steps[0].env"
    with client.stream("toy", "red") as episode, pytest.raises(GrpcCallError) as err:
        episode.step(_obs(0), [StreamAgent("a", _obs(1))])
    assert err.value.field == "steps[0].others[0].own_observation"


# -- health, reflection, shutdown -------------------------------------------------------------


def test_reflection_lists_the_services(client: GrpcClient) -> None:
    db = ProtoReflectionDescriptorDatabase(client.channel)
    assert {"coexist.v1.Inference", "grpc.health.v1.Health"} <= set(db.get_services())
    assert db.FindFileContainingSymbol("coexist.v1.Inference").name == "coexist/v1/inference.proto"


class HeldEngine:
    """The engine, with each batch held until ``release`` is set; ``started`` is set when one
    begins. What happens while a batch is in flight is then a matter of events, not of timing."""

    def __init__(self, engine: Engine) -> None:
        self.engine, self.started, self.release = engine, threading.Event(), threading.Event()

    def act_batch(self, requests: Sequence[ActRequest]) -> list[ActResponse]:
        self.started.set()
        self.release.wait(60)
        return self.engine.act_batch(requests)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.engine, name)


GRACE_S = 15.0  # what the drain below may wait at most; it must end with the call instead


def test_stop_reports_not_serving_then_drains_the_call_in_flight(engine: Engine) -> None:
    held = HeldEngine(engine)
    srv = ServerThread(held)
    try:
        with GrpcClient(srv.target, timeout=10) as client:
            health = health_pb2_grpc.HealthStub(client.channel)
            for name in ("", "coexist.v1.Inference"):
                check = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
                assert check.status == health_pb2.HealthCheckResponse.SERVING
            watch = health.Watch(health_pb2.HealthCheckRequest(service="coexist.v1.Inference"))
            assert next(watch).status == health_pb2.HealthCheckResponse.SERVING

            result: dict[str, Any] = {}
            call = threading.Thread(target=lambda: result.update(answer=client.act_batch([_request()])))
            call.start()
            assert held.started.wait(30)
            # A batch does not block the loop: health answers while the batch is held (it could
            # not before the release, were the loop waiting on it).
            check = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
            assert check.status == health_pb2.HealthCheckResponse.SERVING
            assert call.is_alive() and "answer" not in result
            stopper = threading.Thread(target=srv.stop, args=(GRACE_S,))
            stopper.start()
            assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
            watch.cancel()
            assert stopper.is_alive() and call.is_alive()  # draining: the held call is still on
            held.release.set()
            # It drained: the stop ended with the call, not at the end of the 15 s grace (the
            # call ends within milliseconds of its release here).
            stopper.join(5)
            assert not stopper.is_alive(), f"the stop waited out the {GRACE_S:.0f} s grace"
            call.join(5)
            assert_same(result["answer"][0], engine.act(_request()))
            with pytest.raises(GrpcCallError) as err:
                client.act_request(_request())
            assert err.value.code is grpc.StatusCode.UNAVAILABLE
    finally:
        held.release.set()
        srv.close()


# -- the generated code -----------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_proto_regenerates_the_committed_code_byte_for_byte(tmp_path: Path) -> None:
    subprocess.run(
        ["make", "-s", "-o", ".venv/.installed-all", "proto", f"PROTO_OUT={tmp_path}",
         f"BIN={Path(sys.executable).parent}"],
        cwd=ROOT, check=True, capture_output=True, timeout=60)
    committed = sorted(p.relative_to(GENERATED) for p in GENERATED.rglob("*")
                       if p.is_file() and "__pycache__" not in p.parts)
    fresh = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert committed == fresh
    for rel in committed:
        assert filecmp.cmp(GENERATED / rel, tmp_path / rel, shallow=False), rel
