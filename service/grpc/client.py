"""A synchronous client of ``coexist.v1.Inference``: the engine's request and response types.

``GrpcClient(target)`` has :class:`service.client.RestClient`'s calls — ``act(env, goal,
observation, others, **options)``, ``act_request(ActRequest)``, ``act_batch`` — returning
:class:`service.schema.ActResponse`; a failed call raises :class:`GrpcCallError` (a
``ServiceCallError``) with the status code, the message (the same text REST gives) and the field
it names. ``stream(...)`` runs one episode over ``ActStream``: each ``step`` sends the current
observations only, the server keeps the others' histories.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from service.client import ServiceCallError
from service.grpc._generated.coexist.v1 import inference_pb2 as pb
from service.grpc._generated.coexist.v1 import inference_pb2_grpc as pb_grpc
from service.schema import ActRequest, ActResponse, ArrayLike, OtherAgent, OtherResult

_PIN_KEYS = ("task", "interaction", "goal_inference")


class GrpcCallError(ServiceCallError):
    """A call the server (or this client, for what the wire cannot carry) refused.

    ``status`` is the code's name (as :class:`service.client.ServiceCallError` has it for both
    protocols), ``code`` the ``grpc.StatusCode`` itself.
    """

    def __init__(self, code: grpc.StatusCode, message: str, field: str | None = None) -> None:
        super().__init__(code.name, message, field)
        self.code = code

    @classmethod
    def from_rpc(cls, err: grpc.RpcError) -> GrpcCallError:
        """From grpc's exception: code, details and the ``field`` trailing metadata."""
        call: Any = err
        field = next((v for k, v in (call.trailing_metadata() or ()) if k == "field"), None)
        return cls(call.code(), call.details() or "", field)


def _invalid(message: str, field: str) -> GrpcCallError:
    return GrpcCallError(grpc.StatusCode.INVALID_ARGUMENT, message, field)


# -- encoding --------------------------------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _floats(field_number: int, values: ArrayLike, name: str) -> bytes:
    """A packed ``repeated float`` field, to merge into its message.

    Filling the field value by value costs far more than packing the bytes once, above all from
    a numpy array. The packed encoding is the proto3 default, so nothing differs.
    """
    try:
        raw = np.asarray(values, dtype="<f4").reshape(-1).tobytes()
    except (TypeError, ValueError):
        raise _invalid(f"{name}: must be a list of numbers", name) from None
    return _varint(field_number << 3 | 2) + _varint(len(raw)) + raw


def _pins(versions: Mapping[str, Any], msg: Any) -> None:
    unknown = set(versions) - set(_PIN_KEYS)
    if unknown:
        raise _invalid(f"versions: unknown key(s) {sorted(unknown)}", "versions")
    try:
        if versions.get("task") is not None:
            msg.task = versions["task"]
        if versions.get("goal_inference") is not None:
            msg.goal_inference = versions["goal_inference"]
        for goal, number in (versions.get("interaction") or {}).items():
            msg.interaction[goal] = number
    except (TypeError, ValueError):
        raise _invalid("versions: versions are integers ≥ 1", "versions") from None


def _belief_count(o: OtherAgent) -> int:
    return sum(x is not None for x in (o.history, o.goal, o.goal_probs))


def encode_request(req: ActRequest) -> Any:
    """An ``ActRequest`` message; what the wire cannot carry raises :class:`GrpcCallError`."""
    msg = pb.ActRequest(env=req.env, goal=req.goal, mode=req.mode, sample=req.sample,
                        alias=req.alias or "", explain=req.explain)
    msg.MergeFromString(_floats(3, req.observation, "observation"))
    for i, o in enumerate(req.others):
        name = f"others[{i}]"
        if _belief_count(o) > 1:  # a oneof holds one: say so as the engine would
            raise _invalid(f"{name}: give exactly one of history, goal or goal_probs "
                           f"(got {_belief_count(o)})", name)
        other = msg.others.add(id=o.id)
        other.MergeFromString(_floats(2, o.observation, f"{name}.observation"))
        if o.goal is not None:
            other.goal = o.goal
        elif o.goal_probs is not None:
            _goal_probs(other.goal_probs, o.goal_probs, f"{name}.goal_probs")
        elif o.history is not None:
            history = other.history
            history.SetInParent()
            for k, step in enumerate(o.history):
                history.steps.add().MergeFromString(_floats(1, step, f"{name}.history[{k}]"))
    if req.seed is not None:
        try:
            msg.seed = req.seed
        except (TypeError, ValueError):
            raise _invalid("seed must be a non-negative 63-bit integer", "seed") from None
    if req.versions is not None:
        if not isinstance(req.versions, Mapping):
            raise _invalid("versions: must be an object", "versions")
        msg.versions.SetInParent()
        _pins(req.versions, msg.versions)
    return msg


def _goal_probs(target: Any, probs: Mapping[str, float], name: str) -> None:
    target.SetInParent()
    try:
        for goal, p in probs.items():
            target.probs[goal] = p
    except (AttributeError, TypeError, ValueError):
        raise _invalid(f"{name}: must map goals to probabilities", name) from None


# -- decoding --------------------------------------------------------------------------------


def decode_response(msg: Any) -> ActResponse:
    """An ``ActResponse`` message as the engine's answer (explain fields None unless present)."""
    versions: dict[str, Any] = {}
    if msg.versions.task:
        versions["task"] = msg.versions.task
    if msg.versions.interaction:
        versions["interaction"] = dict(msg.versions.interaction)
    if msg.versions.goal_inference:
        versions["goal_inference"] = msg.versions.goal_inference
    explained = len(msg.task_probs) > 0
    return ActResponse(
        probs=list(msg.probs),
        action=msg.action,
        task_weight=msg.task_weight,
        others=[OtherResult(o.id, dict(o.goal_probs), dict(o.weights)) for o in msg.others],
        versions=versions,
        task_probs=list(msg.task_probs) if explained else None,
        interaction_probs={agent: {g: list(p.values) for g, p in d.goals.items()}
                           for agent, d in msg.interaction_probs.items()} if explained else None,
        skipped_goals=list(msg.skipped_goals),
    )


# -- the client ------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamAgent:
    """Another agent at one stream step: its interaction view and its own current observation.

    The server infers its goal from its recent own observations; give ``goal`` or ``goal_probs``
    instead when they are known.
    """

    id: str
    observation: ArrayLike
    own_observation: ArrayLike | None = None
    goal: str | None = None
    goal_probs: Mapping[str, float] | None = None


class EpisodeStream:
    """One episode over ``ActStream``: ``step`` per control step, ``close`` at the end."""

    _CLOSE = object()

    def __init__(self, stub: Any, first: Any, timeout: float | None) -> None:
        self._first: Any = first
        self._outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._responses: Iterator[Any] = stub.ActStream(self._requests(), timeout=timeout)
        self._lock = threading.Lock()
        self._closed = False
        self.steps = 0

    def _requests(self) -> Iterator[Any]:
        while (msg := self._outbox.get()) is not self._CLOSE:
            yield msg

    def step(self, observation: ArrayLike, others: Sequence[StreamAgent] = ()) -> ActResponse:
        """Send this step's observations; the blended answer."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the episode stream is closed")
            msg = self._first if self._first is not None else pb.StreamStep()
            self._first = None
            msg.MergeFromString(_floats(9, observation, "observation"))
            for i, o in enumerate(others):
                _stream_other(msg.others.add(id=o.id), o, f"others[{i}]")
            self._outbox.put(msg)
            try:
                answer = next(self._responses)
            except grpc.RpcError as err:
                self._closed = True
                raise GrpcCallError.from_rpc(err) from None
            except StopIteration:
                self._closed = True
                raise RuntimeError("the server ended the episode stream") from None
            self.steps += 1
            return decode_response(answer)

    def close(self) -> None:
        """End the episode (the server forgets the others' histories)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._outbox.put(self._CLOSE)
                for _ in self._responses:  # drain to the OK status
                    pass

    def __enter__(self) -> EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stream_other(msg: Any, o: StreamAgent, name: str) -> None:
    msg.MergeFromString(_floats(2, o.observation, f"{name}.observation"))
    if o.own_observation is not None:
        msg.MergeFromString(_floats(3, o.own_observation, f"{name}.own_observation"))
    if o.goal is not None and o.goal_probs is not None:
        raise _invalid(f"{name}: give at most one of goal or goal_probs", name)
    if o.goal is not None:
        msg.goal = o.goal
    elif o.goal_probs is not None:
        _goal_probs(msg.goal_probs, o.goal_probs, f"{name}.goal_probs")


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer <token>`` to every call's metadata."""

    def __init__(self, token: str) -> None:
        self.entry = ("authorization", f"Bearer {token}")

    def _details(self, details: Any) -> Any:
        return _Details(details.method, details.timeout, [*(details.metadata or ()), self.entry],
                        details.credentials, getattr(details, "wait_for_ready", None),
                        getattr(details, "compression", None))

    def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_stream(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)


class _Details(grpc.ClientCallDetails):
    def __init__(self, method: str, timeout: Any, metadata: Any, credentials: Any, wait_for_ready: Any,
                 compression: Any) -> None:
        self.method, self.timeout, self.metadata = method, timeout, metadata
        self.credentials, self.wait_for_ready, self.compression = credentials, wait_for_ready, compression


class GrpcClient:
    """Blocking calls to a coexist gRPC server at ``target`` (``host:port``), with an optional token."""

    def __init__(self, target: str, *, token: str | None = None, timeout: float | None = 30.0,
                 options: Sequence[tuple[str, Any]] = ()) -> None:
        self.channel = grpc.insecure_channel(target, options=list(options))
        channel = grpc.intercept_channel(self.channel, _BearerToken(token)) if token else self.channel
        self._stub = pb_grpc.InferenceStub(channel)
        self.timeout = timeout

    def act(self, env: str, goal: str, observation: ArrayLike, others: Iterable[OtherAgent] = (),
            **options: Any) -> ActResponse:
        """One step: ``options`` are the request's other fields (mode, sample, seed, alias, ...)."""
        return self.act_request(ActRequest(env, goal, observation, tuple(others), **options))

    def act_request(self, request: ActRequest) -> ActResponse:
        """One step, as an ActRequest."""
        try:
            return decode_response(self._stub.Act(encode_request(request), timeout=self.timeout))
        except grpc.RpcError as err:
            raise GrpcCallError.from_rpc(err) from None

    def act_batch(self, requests: Sequence[ActRequest]) -> list[ActResponse]:
        """Many steps, answered in order."""
        batch = pb.ActBatchRequest()
        for i, r in enumerate(requests):
            try:
                batch.requests.append(encode_request(r))
            except GrpcCallError as exc:  # named as the engine names a bad batch item
                raise GrpcCallError(exc.code, f"requests[{i}]: {exc.message}",
                                    f"requests[{i}]" + (f".{exc.field}" if exc.field else "")) from None
        try:
            answer = self._stub.ActBatch(batch, timeout=self.timeout)
        except grpc.RpcError as err:
            raise GrpcCallError.from_rpc(err) from None
        return [decode_response(r) for r in answer.responses]

    def stream(self, env: str, goal: str, *, mode: str = "entropy", sample: bool = True,
               seed: int | None = None, alias: str | None = None,
               versions: Mapping[str, Any] | None = None, explain: bool = False,
               timeout: float | None = None) -> EpisodeStream:
        """Open one episode of one focal agent; its settings go with the first step."""
        first = pb.StreamStep(env=env, goal=goal, mode=mode, sample=sample, alias=alias or "",
                              explain=explain)
        if seed is not None:
            first.seed = seed
        if versions is not None:
            first.versions.SetInParent()
            _pins(versions, first.versions)
        return EpisodeStream(self._stub, first, timeout)

    def close(self) -> None:
        """Close the channel."""
        self.channel.close()

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
