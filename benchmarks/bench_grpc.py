"""gRPC latency on loopback, the cooking case: the adapter over the engine vs. a servicer doing nothing.

The cooking case is issue 5's: one focal agent and 3 others (their goal probabilities given, or
inferred server-side in the stream variant) over random-weight policies — a conv+MLP task policy
and 4 interaction policies, so 12 interaction forwards a step. Both servers run in one child
process on one event loop with ``torch.set_num_threads(1)`` (as ``coexist serve`` does); the
minimal servicer uses the same proto and answers every message with a constant response of the
real one's size. Calls alternate between the two in blocks, so drift hits both alike. The client
sends pre-built messages through the generated stub (unary) or one bidirectional stream; the
engine alone, in process, is timed on the same request to split the total.

Run: ``.venv/bin/python -m benchmarks.run grpc``.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import percentiles, time_each, write_result

FOCAL_GOAL = "tomato_lettuce"
RIGHT_GOALS = ("bread_tomato", "bread_carrot", "bread_banana", "bread_pepper")
OTHERS = 3
BLOCK, BLOCKS, WARMUP = 100, 10, 100  # 1,000 timed calls per figure and server


def build_store(root: Path) -> Any:
    """A migrated SQLite store: the focal task policy, 4 interaction policies, the GI model."""
    from policy_store.artifacts import encode_safetensors
    from policy_store.networks import init_tensors, parse_spec
    from policy_store.store import PolicyStore
    from trainer import envs
    from trainer.architecture import paper_spec

    spec = envs.make("cooking").spec()
    store = PolicyStore.open(f"sqlite:///{root / 'bench.sqlite'}", str(root / "artifacts"),
                             check_schema=False)
    store.upgrade()
    store.register_environment(spec.name, {k: list(v) for k, v in spec.observation_shapes.items()},
                               spec.action_count, list(spec.goals), dict(spec.options), actor="bench")

    def register(kind: str, goal: str, seed: int) -> None:
        view = spec.observation_shapes[kind]
        net = paper_spec(kind, view, action_count=spec.action_count, goal_count=len(spec.goals))
        store.register("cooking", kind, goal, encode_safetensors(init_tensors(parse_spec(net), seed)),
                       net, actor="bench", aliases=["production"])

    register("task", FOCAL_GOAL, 1)
    for i, goal in enumerate(RIGHT_GOALS):
        register("interaction", goal, 10 + i)
    register("goal_inference", "", 99)
    return store


def _views(seed: int) -> dict[str, Any]:
    from trainer import envs

    shapes = envs.make("cooking").spec().observation_shapes
    rng = np.random.default_rng(seed)

    def obs(shape: Any) -> np.ndarray:
        return (rng.random(int(np.prod(shape))) < 0.1).astype(np.float32)  # sparse, like the layers

    return {
        "task": obs(shapes["task"]),
        "interaction": [obs(shapes["interaction"]) for _ in range(OTHERS)],
        "own": [obs(shapes["goal_inference"][1:]) for _ in range(OTHERS)],
    }


def unary_request(history: bool = False) -> Any:
    """The engine's request: 3 others whose goal probabilities the caller gives (or histories)."""
    from service.schema import ActRequest, OtherAgent

    v = _views(0)
    probs = {g: 1 / len(RIGHT_GOALS) for g in RIGHT_GOALS}
    others = [OtherAgent(f"cook-{i}", v["interaction"][i], history=[v["own"][i]] * 3) if history else
              OtherAgent(f"cook-{i}", v["interaction"][i], goal_probs=probs) for i in range(OTHERS)]
    return ActRequest("cooking", FOCAL_GOAL, v["task"], others, sample=True, seed=7)


def stream_steps(inferred: bool) -> list[Any]:
    """Stream messages: the first carries the settings; others' goals given, or inferred."""
    from service.grpc._generated.coexist.v1 import inference_pb2 as pb

    probs = {g: 1 / len(RIGHT_GOALS) for g in RIGHT_GOALS}
    steps = []
    for t in range(8):
        v = _views(t)
        msg = pb.StreamStep(observation=v["task"].tolist())
        if t == 0:
            msg.env, msg.goal, msg.sample, msg.seed = "cooking", FOCAL_GOAL, True, 7
        for i in range(OTHERS):
            other = msg.others.add(id=f"cook-{i}", observation=v["interaction"][i].tolist())
            if inferred:
                other.own_observation.extend(v["own"][i].tolist())
            else:
                other.goal_probs.probs.update(probs)
        steps.append(msg)
    return steps


# -- the server process ----------------------------------------------------------------------


def _serve(root: str, ports: Any, stop: Any) -> None:
    """Child process: the adapter and the minimal servicer, side by side on one event loop."""
    import torch

    torch.set_num_threads(1)
    asyncio.run(_serve_async(Path(root), ports, stop))


async def _serve_async(root: Path, ports: Any, stop: Any) -> None:
    import grpc

    from policy_store.store import PolicyStore
    from service.config import ServiceSettings
    from service.engine import Engine
    from service.grpc import server as adapter
    from service.grpc._generated.coexist.v1 import inference_pb2_grpc as pb_grpc
    from service.grpc.server import encode_response

    settings = ServiceSettings()
    store = PolicyStore.open(f"sqlite:///{root / 'bench.sqlite'}", str(root / "artifacts"),
                             check_schema=False)
    engine = Engine(store, settings)
    constant = encode_response(engine.act(unary_request()))  # also loads and stacks the policies

    class Minimal(pb_grpc.InferenceServicer):
        """Takes the same messages and does nothing: the floor of a grpc.aio servicer."""

        async def Act(self, request: Any, context: Any) -> Any:
            return constant

        async def ActStream(self, request_iterator: Any, context: Any) -> None:
            while (await context.read()) is not grpc.aio.EOF:
                await context.write(constant)

    requests = {False: unary_request(), True: unary_request(history=True)}

    class EngineOnly(pb_grpc.InferenceServicer):
        """The engine on a request decoded beforehand, answered with the constant: no adapter."""

        async def Act(self, request: Any, context: Any) -> Any:
            engine.act(requests[False])
            return constant

        async def ActStream(self, request_iterator: Any, context: Any) -> None:
            while (msg := await context.read()) is not grpc.aio.EOF:
                engine.act(requests[bool(msg.others) and bool(msg.others[0].own_observation)])
                await context.write(constant)

    servers = {}
    for name, servicer in (("minimal", Minimal()), ("engine_only", EngineOnly())):
        servers[name] = grpc.aio.server(
            options=[("grpc.max_receive_message_length", settings.max_body_bytes)])
        pb_grpc.add_InferenceServicer_to_server(servicer, servers[name])
    found = {name: s.add_insecure_port("127.0.0.1:0") for name, s in servers.items()}
    full = await adapter.create_server(engine, "127.0.0.1", 0, max_message_bytes=settings.max_body_bytes)
    for s in servers.values():
        await s.start()
    await adapter.start(full)
    ports.put({"adapter": adapter.bound_port(full), **found})
    while not stop.is_set():
        await asyncio.sleep(0.05)
    await adapter.stop(full, 1)
    for s in servers.values():
        await s.stop(1)
    store.close()


# -- the client side -------------------------------------------------------------------------


def _interleaved(calls: dict[str, Any]) -> dict[str, list[float]]:
    """Time each callable in alternating blocks; the per-call seconds of each."""
    for fn in calls.values():
        time_each(fn, WARMUP, warmup=0)
    out: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(BLOCKS):
        for name, fn in calls.items():
            out[name] += time_each(fn, BLOCK, warmup=2)
    return out


class _Stream:
    """One open ActStream: ``step()`` sends the next message and waits for its answer."""

    def __init__(self, stub: Any, steps: list[Any]) -> None:
        import queue

        self._outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._steps, self._t = steps, 0
        self._responses = stub.ActStream(iter(self._outbox.get, None))

    def step(self) -> Any:
        t, self._t = self._t, self._t + 1
        self._outbox.put(self._steps[0] if t == 0 else self._steps[1 + (t - 1) % (len(self._steps) - 1)])
        return next(self._responses)

    def close(self) -> None:
        self._outbox.put(None)
        for _ in self._responses:
            pass


def _measure(ports: dict[str, int]) -> dict[str, Any]:
    import grpc

    from service.grpc._generated.coexist.v1 import inference_pb2_grpc as pb_grpc
    from service.grpc.client import GrpcClient, encode_request

    channels = {name: grpc.insecure_channel(f"127.0.0.1:{port}") for name, port in ports.items()}
    stubs = {name: pb_grpc.InferenceStub(ch) for name, ch in channels.items()}
    message = encode_request(unary_request())
    figures: dict[str, Any] = {"request_bytes": message.ByteSize()}

    samples = _interleaved({name: (lambda s=stub: s.Act(message)) for name, stub in stubs.items()})
    figures["act"] = _compare(samples)

    for label, inferred in (("stream", False), ("stream_inferred_goals", True)):
        steps = stream_steps(inferred)
        streams = {name: _Stream(stub, steps) for name, stub in stubs.items()}
        samples = _interleaved({name: s.step for name, s in streams.items()})
        for s in streams.values():
            s.close()
        figures[label] = _compare(samples)
        figures[label]["message_bytes"] = steps[1].ByteSize()

    # What a Python caller sees, encoding and decoding included.
    with GrpcClient(f"127.0.0.1:{ports['adapter']}") as client:
        request = unary_request()
        figures["act_via_grpc_client"] = percentiles(time_each(lambda: client.act_request(request), 1000,
                                                               warmup=100))
    for ch in channels.values():
        ch.close()
    return figures


def _compare(samples: dict[str, list[float]]) -> dict[str, Any]:
    adapter, minimal = percentiles(samples["adapter"]), percentiles(samples["minimal"])
    engine_only = percentiles(samples["engine_only"])
    return {"adapter": adapter, "minimal_servicer": minimal, "engine_only_servicer": engine_only,
            "ratio_p50": adapter["p50_ms"] / minimal["p50_ms"],
            "ratio_p99": adapter["p99_ms"] / minimal["p99_ms"],
            # the adapter's own cost (parse, encode, off-loop call) under the same conditions
            "adapter_over_engine_only_p50": adapter["p50_ms"] / engine_only["p50_ms"],
            "adapter_added_p50_ms": adapter["p50_ms"] - engine_only["p50_ms"]}


def _stepper(engine: Any, steps: list[Any]) -> Any:
    """engine.act on the stream's requests, histories kept as the adapter keeps them."""
    from service.grpc.server import _Episode

    episode = _Episode.start(engine, steps[0])
    engine.act(episode.request(steps[0]))
    return lambda: engine.act(episode.request(steps[1]))


def _engine_alone(root: Path) -> dict[str, Any]:
    """The engine in process on the same requests: what the adapter adds is total − this − floor."""
    import torch

    from policy_store.store import PolicyStore
    from service.engine import Engine

    torch.set_num_threads(1)
    store = PolicyStore.open(f"sqlite:///{root / 'bench.sqlite'}", str(root / "artifacts"),
                             check_schema=False)
    engine = Engine(store)
    request = unary_request()
    out = {"act": percentiles(time_each(lambda: engine.act(request), 1500, warmup=100))}
    for label, inferred in (("stream", False), ("stream_inferred_goals", True)):
        steps = stream_steps(inferred)
        out[label] = percentiles(time_each(_stepper(engine, steps), 1500, warmup=100))
    store.close()
    return out


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="coexist-bench-grpc-") as tmp:
        root = Path(tmp)
        build_store(root).close()
        ctx = mp.get_context("spawn")
        ports, stop = ctx.Queue(), ctx.Event()
        child = ctx.Process(target=_serve, args=(tmp, ports, stop), daemon=True)
        child.start()
        try:
            t0 = time.perf_counter()
            figures = _measure(ports.get(timeout=120))
            figures["seconds"] = time.perf_counter() - t0
        finally:
            stop.set()
            child.join(10)
        figures["engine_in_process"] = _engine_alone(root)
    path = write_result("grpc", figures, case="cooking: 1 focal, 3 others, 4 interaction goals")
    for label in ("act", "stream", "stream_inferred_goals"):
        f = figures[label]
        print(f"  {label:22s} p50/p99 ms: adapter {f['adapter']['p50_ms']:.3f}/{f['adapter']['p99_ms']:.3f}"
              f"  minimal {f['minimal_servicer']['p50_ms']:.3f}/{f['minimal_servicer']['p99_ms']:.3f}"
              f"  engine-only {f['engine_only_servicer']['p50_ms']:.3f}"
              f"  | adapter/minimal {f['ratio_p50']:.2f}  adapter/engine-only "
              f"{f['adapter_over_engine_only_p50']:.3f}  engine in process "
              f"{figures['engine_in_process'][label]['p50_ms']:.3f}")
    print(f"  -> {path}")


if __name__ == "__main__":
    main()
