"""The gRPC adapter: ``coexist.v1.Inference`` over :class:`service.engine.Engine`, on grpc.aio.

A thin adapter, as REST's: parse the protobuf into :class:`service.schema.ActRequest`, call the
engine, encode the answer. Every check and every error message is the engine's; a
:class:`~service.errors.ServiceError` becomes the status its ``grpc_code`` names, with the same
message REST gives and the field in the trailing metadata ``field``.

A step (``Act``, a stream message) runs on the event loop, as REST's routes do: it takes about a
millisecond, and handing it to a thread costs a sizeable part of that again
(``benchmarks/bench_grpc.py``). A batch, up to ``max_batch`` steps, runs on a small thread pool
so that the loop (shared with REST under ``coexist serve``) keeps answering meanwhile.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import struct
import weakref
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from service.auth import Authenticator
from service.checks import check_vector
from service.engine import Engine
from service.errors import InvalidRequestError, ServiceError
from service.grpc import registry
from service.grpc._generated.coexist.v1 import inference_pb2 as pb
from service.grpc.registry import authorization
from service.offloop import StoreCalls
from service.schema import ActRequest, ActResponse, OtherAgent

log = logging.getLogger("coexist.grpc")
SERVICE_NAME = "coexist.v1.Inference"
_BATCH_THREADS = 2  # batches at once off the loop; torch runs one intra-op thread per call


# -- wire → engine ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Malformed:
    """What the deserializer hands on when the bytes are not the message: answered, not raised."""

    error: str


def _tolerant(parse: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """A request deserializer that turns undecodable bytes into :class:`_Malformed`.

    Left to grpc, a deserializer's exception becomes an INTERNAL status; bad bytes are the
    caller's mistake, so they get INVALID_ARGUMENT like any other bad input.
    """

    def deserialize(data: bytes) -> Any:
        try:
            return parse(data)
        except Exception as exc:  # DecodeError, or anything upb raises on garbage
            return _Malformed(f"malformed protobuf message: {exc}")

    return deserialize


def _versions(msg: Any) -> dict[str, Any]:
    """The pins of a ``Versions`` message as the engine's mapping."""
    pins: dict[str, Any] = {}
    if msg.HasField("task"):
        pins["task"] = msg.task
    if msg.interaction:
        pins["interaction"] = dict(msg.interaction)
    if msg.HasField("goal_inference"):
        pins["goal_inference"] = msg.goal_inference
    return pins


def _other(msg: Any) -> OtherAgent:
    belief = msg.WhichOneof("belief")
    if belief == "history":
        return OtherAgent(msg.id, msg.observation, history=[s.values for s in msg.history.steps])
    if belief == "goal":
        return OtherAgent(msg.id, msg.observation, goal=msg.goal)
    if belief == "goal_probs":
        return OtherAgent(msg.id, msg.observation, goal_probs=dict(msg.goal_probs.probs))
    return OtherAgent(msg.id, msg.observation)


def decode_request(msg: Any) -> ActRequest:
    """An ``ActRequest`` message as the engine's request (repeated floats are read by numpy as-is)."""
    return ActRequest(
        env=msg.env,
        goal=msg.goal,
        observation=msg.observation,
        others=[_other(o) for o in msg.others],
        mode=msg.mode or "entropy",
        sample=msg.sample,
        seed=msg.seed if msg.HasField("seed") else None,
        alias=msg.alias or None,
        versions=_versions(msg.versions) if msg.HasField("versions") else None,
        explain=msg.explain,
    )


# -- engine → wire ---------------------------------------------------------------------------


def encode_response(resp: ActResponse) -> Any:
    """The engine's answer as an ``ActResponse`` message."""
    versions = resp.versions
    out = pb.ActResponse(
        probs=resp.probs,
        action=resp.action,
        task_weight=resp.task_weight,
        others=[pb.OtherResult(id=o.id, goal_probs=o.goal_probs, weights=o.weights)
                for o in resp.others],
        versions=pb.ResolvedVersions(task=versions.get("task", ""),
                                     interaction=versions.get("interaction", {}),
                                     goal_inference=versions.get("goal_inference", "")),
        skipped_goals=resp.skipped_goals,
    )
    if resp.task_probs is not None:
        out.task_probs.extend(resp.task_probs)
        for agent, by_goal in (resp.interaction_probs or {}).items():
            goals = out.interaction_probs[agent].goals
            for goal, probs in by_goal.items():
                goals[goal].values.extend(probs)
    return out


# -- streams ---------------------------------------------------------------------------------


def stream_seed(seed: int, step: int) -> int:
    """The sampling seed of step ``step`` of a stream seeded with ``seed`` (63 bits, portable).

    A unary ``Act`` with this seed draws the same action as the stream did at that step.
    """
    digest = hashlib.blake2b(struct.pack("<qq", seed, step), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


@dataclass
class _Episode:
    """One stream's settings (from its first message) and the others' recent own observations."""

    env: str
    goal: str
    mode: str
    sample: bool
    seed: int | None
    alias: str | None
    versions: dict[str, Any] | None
    explain: bool
    history_length: int
    own_shape: tuple[int, ...]
    histories: dict[str, deque[np.ndarray]] = field(default_factory=dict)
    step: int = 0

    @classmethod
    def start(cls, engine: Engine, first: Any) -> _Episode:
        env = engine.environment(first.env)
        gi_shape = tuple(env.observation_shapes["goal_inference"])
        seed = first.seed if first.HasField("seed") else None
        if seed is not None and seed < 0:
            raise InvalidRequestError("seed must be a non-negative 63-bit integer", "seed")
        return cls(env=first.env, goal=first.goal, mode=first.mode or "entropy",
                   sample=first.sample, seed=seed, alias=first.alias or None,
                   versions=_versions(first.versions) if first.HasField("versions") else None,
                   explain=first.explain, history_length=gi_shape[0], own_shape=gi_shape[1:])

    def request(self, msg: Any) -> ActRequest:
        """This step's request: the others' histories updated with their own observations."""
        for name in ("env", "goal"):
            value = getattr(msg, name)
            if value and value != getattr(self, name):
                raise InvalidRequestError(
                    f"{name}: the stream's {name} is {getattr(self, name)!r}; it cannot change "
                    f"mid-episode (got {value!r})", name)
        previous, self.histories = self.histories, {}  # whoever is absent now has left
        others = []
        for i, o in enumerate(msg.others):
            history = previous.get(o.id) or deque(maxlen=self.history_length)
            if o.own_observation:
                history.append(check_vector(o.own_observation, self.own_shape,
                                       f"others[{i}].own_observation"))
            self.histories[o.id] = history
            belief = o.WhichOneof("belief")
            if belief == "goal":
                others.append(OtherAgent(o.id, o.observation, goal=o.goal))
            elif belief == "goal_probs":
                others.append(OtherAgent(o.id, o.observation, goal_probs=dict(o.goal_probs.probs)))
            elif history:
                pad = [history[0]] * (self.history_length - len(history))
                others.append(OtherAgent(o.id, o.observation, history=[*pad, *history]))
            else:
                raise InvalidRequestError(
                    f"others[{i}]: send its own_observation (its goal is inferred from its recent "
                    "ones), or its goal or goal_probs", f"others[{i}].own_observation")
        seed = None if self.seed is None else stream_seed(self.seed, self.step)
        return ActRequest(env=self.env, goal=self.goal, observation=msg.observation, others=others,
                          mode=self.mode, sample=self.sample, seed=seed, alias=self.alias,
                          versions=self.versions, explain=self.explain)


# -- the servicer ----------------------------------------------------------------------------


def _ascii(text: str) -> str:
    return text.encode("ascii", "backslashreplace").decode("ascii")


async def _abort(context: grpc.aio.ServicerContext, exc: ServiceError) -> None:
    metadata = (("field", _ascii(exc.field)),) if exc.field else ()
    await context.abort(getattr(grpc.StatusCode, exc.grpc_code), exc.message, metadata)


class InferenceServicer:
    """``coexist.v1.Inference``: each method parses, calls the engine, encodes."""

    def __init__(self, engine: Engine, executor: ThreadPoolExecutor, auth: Authenticator | None = None
                 ) -> None:
        self.engine, self._executor, self.auth = engine, executor, auth
        self._calls = StoreCalls(engine, engine.settings.store_wait_s)  # store I/O off the loop
        # Just before the drain's grace ends, streams still open are cancelled by us and end with
        # UNAVAILABLE, rather than by grpc (which logs a traceback for each).
        self.streams: set[asyncio.Task[Any]] = set()
        self.closing = False

    async def _authorize(self, context: grpc.aio.ServicerContext) -> None:
        """The infer scope, when the service requires a token for it (as REST's /v1/act)."""
        if self.auth is not None and self.auth.require_infer:
            header = authorization(context)
            try:
                if self.auth.answers_without_store(header, "infer"):
                    self.auth.check(header, "infer")
                else:
                    await self._calls.run(self.auth.check, header, "infer")
            except ServiceError as exc:
                await _abort(context, exc)


    async def Act(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """One control step."""
        await self._authorize(context)
        if isinstance(request, _Malformed):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.error)
        try:
            return encode_response(await self._calls.act(decode_request(request)))
        except ServiceError as exc:
            await _abort(context, exc)

    async def ActBatch(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """Many steps in order; a bad item fails the call, naming its index."""
        await self._authorize(context)
        if isinstance(request, _Malformed):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.error)
        try:
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(self._executor, _act_batch, self.engine, request)
        except ServiceError as exc:
            await _abort(context, exc)

    async def ActStream(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> None:
        """One episode: read a step, answer it, until the caller closes its side."""
        await self._authorize(context)
        task = asyncio.current_task()
        assert task is not None
        self.streams.add(task)
        try:
            await self._episode(context)
        except asyncio.CancelledError:
            if not self.closing:
                raise
            log.debug("ActStream ended by the server's shutdown")
            await context.abort(grpc.StatusCode.UNAVAILABLE,
                                "the server is shutting down: open a new stream (to another replica)")
        finally:
            self.streams.discard(task)

    def close_streams(self) -> None:
        """End every open stream (each with UNAVAILABLE, between or during a step)."""
        self.closing = True
        for task in list(self.streams):
            task.cancel()

    async def _episode(self, context: grpc.aio.ServicerContext) -> None:
        episode: _Episode | None = None
        step = 0
        while True:
            msg = await context.read()
            if msg is grpc.aio.EOF:
                return
            if isinstance(msg, _Malformed):
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"steps[{step}]: {msg.error}")
            try:
                if episode is None:
                    episode = await self._calls.run(_Episode.start, self.engine, msg)
                answer = encode_response(await self._calls.act(episode.request(msg)))
                episode.step += 1
            except ServiceError as exc:
                where = f"steps[{step}]" + (f".{exc.field}" if exc.field else "")
                await _abort(context, type(exc)(f"steps[{step}]: {exc.message}", where))
            await context.write(answer)
            step += 1


def _act_batch(engine: Engine, msg: Any) -> Any:
    responses = engine.act_batch([decode_request(r) for r in msg.requests])
    return pb.ActBatchResponse(responses=[encode_response(r) for r in responses])


# -- the server ------------------------------------------------------------------------------


@dataclass
class _ServerParts:
    health: HealthServicer
    executor: ThreadPoolExecutor
    port: int
    inference: InferenceServicer


_PARTS: weakref.WeakKeyDictionary[grpc.aio.Server, _ServerParts] = weakref.WeakKeyDictionary()


def _handlers(servicer: InferenceServicer) -> dict[str, grpc.RpcMethodHandler]:
    return {
        "Act": grpc.unary_unary_rpc_method_handler(
            servicer.Act, request_deserializer=_tolerant(pb.ActRequest.FromString),
            response_serializer=pb.ActResponse.SerializeToString),
        "ActBatch": grpc.unary_unary_rpc_method_handler(
            servicer.ActBatch, request_deserializer=_tolerant(pb.ActBatchRequest.FromString),
            response_serializer=pb.ActBatchResponse.SerializeToString),
        "ActStream": grpc.stream_stream_rpc_method_handler(
            servicer.ActStream, request_deserializer=_tolerant(pb.StreamStep.FromString),
            response_serializer=pb.ActResponse.SerializeToString),
    }


async def create_server(engine: Engine, host: str, port: int, *, max_message_bytes: int,
                        auth: Authenticator | None = None) -> grpc.aio.Server:
    """A server (not started) with Inference, health (SERVING) and reflection on ``host:port``.

    With ``auth``, also the Registry service (reads and alias moves), and Inference calls need an
    infer token when ``auth.require_infer`` says so.

    ``port`` 0 binds an ephemeral port; :func:`bound_port` tells which. A message over
    ``max_message_bytes`` is refused with RESOURCE_EXHAUSTED.
    """
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", max_message_bytes)])
    executor = ThreadPoolExecutor(_BATCH_THREADS, thread_name_prefix="coexist-grpc")
    inference = InferenceServicer(engine, executor, auth)
    handlers = _handlers(inference)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)
    services = [SERVICE_NAME]
    if auth is not None:
        registry_handlers = registry.handlers(registry.RegistryServicer(engine.store, auth))
        server.add_generic_rpc_handlers(
            (grpc.method_handlers_generic_handler(registry.SERVICE_NAME, registry_handlers),))
        services.append(registry.SERVICE_NAME)

    health = HealthServicer()
    for name in ("", *services):
        await health.set(name, health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    reflection.enable_server_reflection(
        (*services, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME), server)

    address = f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"
    bound = server.add_insecure_port(address)
    if bound == 0:
        raise OSError(f"could not bind gRPC to {address}")
    _PARTS[server] = _ServerParts(health, executor, bound, inference)
    return server


def bound_port(server: grpc.aio.Server) -> int:
    """The port a server from :func:`create_server` listens on."""
    return _PARTS[server].port


async def start(server: grpc.aio.Server) -> None:
    """Start serving."""
    await server.start()
    log.info("gRPC serving on port %d", bound_port(server))


async def stop(server: grpc.aio.Server, grace: float) -> None:
    """Graceful stop: health NOT_SERVING first, then refuse new calls and let in-flight ones finish.

    Open ``ActStream`` episodes may go on stepping for most of ``grace``; those still open half a
    second before it ends are closed with UNAVAILABLE ("open a new stream"), so that grpc has
    nothing left to cancel."""
    parts = _PARTS[server]
    await parts.health.enter_graceful_shutdown()
    closer = asyncio.get_running_loop().call_later(max(0.0, grace - 0.5), parts.inference.close_streams)
    try:
        await server.stop(grace)
    finally:
        closer.cancel()
    parts.executor.shutdown(wait=False)
