"""What the service tests (and the deployment tests) share: the toy store's contents, toy
requests, the bad requests every protocol refuses, and a gRPC server on a background loop."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine
from typing import Any

import numpy as np

from policy_store.store import PolicyStore
from service.errors import InvalidRequestError, NotFoundError
from service.grpc import server as grpc_server
from service.schema import ActRequest, OtherAgent
from tests.policy_store.helpers import TOY_ENV, toy_spec, toy_weights


def populate(store: PolicyStore) -> None:
    """Task (2 versions of red), interaction and GI policies of the toy env, aliased production."""
    store.register_environment(**TOY_ENV, actor="tester")
    for i, goal in enumerate(TOY_ENV["goals"]):
        store.register("toy", "task", goal, toy_weights("task", 10 + i), toy_spec("task"),
                       actor="tester", aliases=["production"])
        store.register("toy", "interaction", goal, toy_weights("interaction", 20 + i),
                       toy_spec("interaction"), actor="tester", aliases=["production"],
                       trained_against=[f"toy/task/{goal}@1"])
    store.register("toy", "task", "red", toy_weights("task", 99), toy_spec("task"), actor="tester")
    store.register("toy", "goal_inference", "", toy_weights("goal_inference", 30),
                   toy_spec("goal_inference"), actor="tester", aliases=["production"])


OBS = 18  # the toy env's 2×3×3 view


def toy_obs(seed: int, n: int = OBS) -> list[float]:
    """A toy observation: ``n`` floats drawn from ``seed``."""
    return np.random.default_rng(seed).uniform(0, 1, n).astype(np.float32).tolist()


def toy_request(**changes: object) -> ActRequest:
    """A toy request (two others: one with goal probabilities, one with a history), changed."""
    base: dict[str, object] = dict(
        env="toy", goal="red", observation=toy_obs(0),
        others=[OtherAgent("a", toy_obs(1), goal_probs={"red": 0.2, "green": 0.3, "blue": 0.5}),
                OtherAgent("b", toy_obs(2), history=[toy_obs(3), toy_obs(4), toy_obs(5)])],
        sample=False)
    base.update(changes)
    return ActRequest(**base)  # type: ignore[arg-type]


# A request changed so, the engine's error, its field and a part of its message: every protocol's
# tests of bad input run through these (tests/service/test_engine.py, test_grpc.py).
BAD_REQUESTS: list[tuple[dict[str, object], type[Exception], str, str]] = [
        ({"env": "nowhere"}, NotFoundError, "env", "unknown environment 'nowhere'"),
        ({"goal": "purple"}, InvalidRequestError, "goal", "unknown goal 'purple'"),
        ({"observation": [0.0] * 17}, InvalidRequestError, "observation", "expected 18 values"),
        ({"observation": [float("nan")] * 18}, InvalidRequestError, "observation", "NaN"),
        ({"observation": ["x"] * 18}, InvalidRequestError, "observation", "list of numbers"),
        ({"mode": "greedy"}, InvalidRequestError, "mode", "unknown mode 'greedy'"),
        ({"alias": "nope"}, NotFoundError, "goal", "no version of toy/task/red under alias 'nope'"),
        ({"alias": "Bad Alias"}, InvalidRequestError, "alias", "invalid alias"),
        ({"others": [OtherAgent("a", toy_obs(1), goal="red"), OtherAgent("a", toy_obs(2), goal="red")]},
         InvalidRequestError, "others[1].id", "duplicate id 'a'"),
        ({"others": [OtherAgent(f"o{i}", toy_obs(i), goal="red") for i in range(17)]},
         InvalidRequestError, "others", "at most 16"),
        ({"others": [OtherAgent("a", toy_obs(1))]}, InvalidRequestError, "others[0]",
         "exactly one of history, goal or goal_probs (got 0)"),
        ({"others": [OtherAgent("a", toy_obs(1), goal="red", goal_probs={"red": 1.0})]},
         InvalidRequestError, "others[0]", "(got 2)"),
        ({"others": [OtherAgent("a", toy_obs(1), history=[toy_obs(2), toy_obs(3)])]},
         InvalidRequestError, "others[0].history", "last 3 observations"),
        ({"others": [OtherAgent("a", toy_obs(1), history=[toy_obs(2), toy_obs(3), toy_obs(4, 5)])]},
         InvalidRequestError, "others[0].history[2]", "expected 18 values"),
        ({"others": [OtherAgent("a", toy_obs(1), goal_probs={"red": 0.5, "green": 0.4})]},
         InvalidRequestError, "others[0].goal_probs", "sum to 0.9"),
        ({"others": [OtherAgent("a", toy_obs(1), goal_probs={"red": -0.5, "green": 1.5})]},
         InvalidRequestError, "others[0].goal_probs", "≥ 0"),
        ({"others": [OtherAgent("a", toy_obs(1), goal_probs={"mauve": 1.0})]},
         InvalidRequestError, "others[0].goal_probs", "unknown goal 'mauve'"),
        ({"others": [OtherAgent("a", toy_obs(1), goal="mauve")]},
         InvalidRequestError, "others[0].goal", "unknown goal 'mauve'"),
        ({"others": [OtherAgent("a", toy_obs(1, 4), goal="red")]},
         InvalidRequestError, "others[0].observation", "expected 18 values"),
        ({"versions": {"task": 0}}, InvalidRequestError, "versions.task", "version number"),
        ({"versions": {"critic": 1}}, InvalidRequestError, "versions", "unknown key"),
        ({"seed": -1, "sample": True}, InvalidRequestError, "seed", "non-negative"),
]


MAX_MESSAGE = 64 * 1024  # the gRPC test servers' message limit


class ServerThread:
    """A grpc.aio server from ``create_server`` on its own event loop in a background thread."""

    def __init__(self, engine: Any, **options: Any) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = self.run(grpc_server.create_server(engine, "127.0.0.1", 0,
                                                         max_message_bytes=MAX_MESSAGE, **options))
        self.run(grpc_server.start(self.server))
        self.target = f"127.0.0.1:{grpc_server.bound_port(self.server)}"
        self.stopped = False

    def run(self, coro: Coroutine[Any, Any, Any], timeout: float = 20) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self, grace: float) -> None:
        self.stopped = True
        self.run(grpc_server.stop(self.server, grace))

    def close(self) -> None:
        if not self.stopped:
            self.stop(0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


def assert_same_request(got: ActRequest, want: ActRequest) -> None:
    """``got`` (a parser's, float32 arrays) carries exactly what ``want`` does."""
    assert (got.env, got.goal, got.mode, got.sample, got.seed, got.alias, got.explain, got.versions) == (
        want.env, want.goal, want.mode, want.sample, want.seed, want.alias, want.explain, want.versions)
    assert isinstance(got.observation, np.ndarray) and got.observation.dtype == np.float32
    np.testing.assert_array_equal(got.observation, np.asarray(want.observation, np.float32).reshape(-1))
    assert len(got.others) == len(want.others)
    for g, w in zip(got.others, want.others, strict=True):
        assert (g.id, g.goal, g.goal_probs) == (w.id, w.goal, w.goal_probs)
        np.testing.assert_array_equal(g.observation, np.asarray(w.observation, np.float32))
        if w.history is None:
            assert g.history is None
        else:
            np.testing.assert_array_equal(g.history, np.asarray(w.history, np.float32))
