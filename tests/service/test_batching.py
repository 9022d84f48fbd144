"""Steps answered together: the same answers as alone, their own errors, no wait for a lone step."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo
from service.config import ServiceSettings
from service.engine import Engine
from service.errors import InvalidRequestError, ServiceError
from service.offloop import StoreCalls
from service.schema import ActRequest, ActResponse, OtherAgent
from tests.service.helpers import toy_request

ZOO = Path(__file__).resolve().parents[2] / "zoo"


@pytest.fixture(scope="module")
def zoo_engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    root = tmp_path_factory.mktemp("zoo-store")
    store = PolicyStore.open(f"sqlite:///{root / 'store.db'}", str(root / "artifacts"),
                             check_schema=False)
    store.upgrade()
    import_zoo(store, ZOO, actor="test")
    yield Engine(store, ServiceSettings())
    store.close()


def _requests(engine: Engine, env_name: str, count: int, seed: int) -> list[ActRequest]:
    """Steps of ``env_name`` with random observations: every goal, 0–3 others, every way of
    giving an other's goal, every mode, sampled with seeds."""
    env = engine.environment(env_name)
    shapes = env.observation_shapes
    rng = np.random.default_rng(seed)
    goals = list(env.goals)
    modes = ["entropy", "equal", "task"]

    def arr(shape: list[int]) -> np.ndarray:
        return rng.random(shape, dtype=np.float32)

    out = []
    for i in range(count):
        others = []
        for j in range(i % 4):
            kind = (i + j) % 3
            others.append(OtherAgent(
                f"o{j}", arr(shapes["interaction"]),
                history=arr(shapes["goal_inference"]) if kind == 0 else None,
                goal=goals[j % len(goals)] if kind == 1 else None,
                goal_probs={g: 1 / len(goals) for g in goals} if kind == 2 else None))
        out.append(ActRequest(env=env_name, goal=goals[i % len(goals)],
                              observation=arr(shapes["task"]), others=others,
                              mode=modes[i % len(modes)], sample=True, seed=1000 + i,
                              explain=True))
    return out


@pytest.mark.parametrize("env_name", ["cooking", "particle", "foraging"])
def test_answers_together_are_the_answers_alone(zoo_engine: Engine, env_name: str) -> None:
    reqs = _requests(zoo_engine, env_name, 24, seed=7)
    alone = [zoo_engine.act(r) for r in reqs]
    together = zoo_engine.act_many(reqs)
    batch = zoo_engine.act_batch(reqs)
    assert len(together) == len(batch) == len(reqs)
    worst = 0.0
    for a, t, b in zip(alone, together, batch, strict=True):
        assert isinstance(t, ActResponse)
        for other in (t, b):
            worst = max(worst, float(np.max(np.abs(np.subtract(a.probs, other.probs)))))
            assert other.action == a.action  # the same seed, the same draw
            assert other.task_weight == pytest.approx(a.task_weight, abs=1e-6)
            assert other.versions == a.versions
            assert [o.goal_probs.keys() for o in other.others] == [o.goal_probs.keys()
                                                                   for o in a.others]
            for oa, ob in zip(a.others, other.others, strict=True):
                assert ob.goal_probs == pytest.approx(oa.goal_probs, abs=1e-6)
                assert ob.weights == pytest.approx(oa.weights, abs=1e-6)
    assert worst <= 1e-6


def test_a_bad_step_fails_only_itself(engine: Engine) -> None:
    good = toy_request(sample=True, seed=3)
    answers = engine.act_many([good, toy_request(goal="purple"), good,
                               toy_request(observation=[0.0] * 17)])
    assert isinstance(answers[0], ActResponse) and isinstance(answers[2], ActResponse)
    alone = engine.act(good).probs
    np.testing.assert_allclose(answers[0].probs, alone, atol=1e-6)
    np.testing.assert_allclose(answers[2].probs, alone, atol=1e-6)
    assert isinstance(answers[1], InvalidRequestError) and answers[1].field == "goal"
    assert isinstance(answers[3], InvalidRequestError) and answers[3].field == "observation"
    with pytest.raises(InvalidRequestError) as err:
        engine.act_batch([good, toy_request(goal="purple")])
    assert err.value.field == "requests[1].goal"


def test_concurrent_steps_run_as_one_batch_and_a_lone_one_does_not_wait(engine: Engine) -> None:
    engine.act(toy_request())  # loads everything: the batches below need nothing from the store
    calls = StoreCalls(engine, 5.0)
    reqs = [toy_request(sample=True, seed=s) for s in range(20)]
    want = [engine.act(r) for r in reqs]

    async def together() -> list[ActResponse]:
        return list(await asyncio.gather(*(calls.act(r) for r in reqs)))

    got = asyncio.run(together())
    assert [g.action for g in got] == [w.action for w in want]
    np.testing.assert_allclose([g.probs for g in got], [w.probs for w in want], atol=1e-6)
    assert (engine.stats.batches, engine.stats.batched_steps) == (1, 20)

    slow = Engine(engine.store, ServiceSettings(batch_delay_s=0.1))
    slow.act(toy_request())
    slow_calls = StoreCalls(slow, 5.0)

    async def alone() -> tuple[float, float]:
        t0 = time.perf_counter()
        await slow_calls.act(reqs[0])
        lone = time.perf_counter() - t0
        t0 = time.perf_counter()
        await asyncio.gather(*(slow_calls.act(r) for r in reqs[:3]))
        return lone, time.perf_counter() - t0

    lone, three = asyncio.run(alone())
    assert lone < 0.05  # a lone step never waits for the 0.1 s delay
    assert three >= 0.09  # a batch of three waited for more
    assert (slow.stats.batches, slow.stats.batched_steps) == (2, 4)


def test_the_batch_limit_splits_and_errors_reach_their_own_caller(engine: Engine) -> None:
    small = Engine(engine.store, ServiceSettings(batch_max=4))
    small.act(toy_request())
    calls = StoreCalls(small, 5.0)
    reqs = [toy_request(sample=True, seed=s) for s in range(10)]
    reqs[5] = toy_request(goal="purple")

    async def run() -> list[ActResponse | BaseException]:
        return list(await asyncio.gather(*(calls.act(r) for r in reqs), return_exceptions=True))

    got = asyncio.run(run())
    assert isinstance(got[5], InvalidRequestError) and got[5].field == "goal"
    assert all(isinstance(g, ActResponse) for i, g in enumerate(got) if i != 5)
    # 4 + 4 (one of them the bad step) + 2
    assert (small.stats.batched_steps, small.stats.batches) == (9, 3)


def test_a_step_that_needs_the_store_is_answered_off_the_loop(toy_store: PolicyStore) -> None:
    fresh = Engine(toy_store, ServiceSettings())  # nothing loaded yet
    calls = StoreCalls(fresh, 5.0)
    reqs = [toy_request(sample=True, seed=s) for s in range(5)]

    async def run() -> list[ActResponse]:
        return list(await asyncio.gather(*(calls.act(r) for r in reqs)))

    got = asyncio.run(run())
    want = [Engine(toy_store, ServiceSettings()).act(r) for r in reqs]
    assert [g.action for g in got] == [w.action for w in want]
    np.testing.assert_allclose([g.probs for g in got], [w.probs for w in want], atol=1e-6)
    assert fresh.stats.loads >= 5  # task, 3 interaction, GI: loaded by the off-loop steps
    assert fresh.stats.errors == 0


def test_service_errors_keep_their_type_through_the_batcher(engine: Engine) -> None:
    calls = StoreCalls(engine, 5.0)

    async def run() -> BaseException | ActResponse:
        return (await asyncio.gather(calls.act(toy_request(env="nowhere")),
                                     return_exceptions=True))[0]

    got = asyncio.run(run())
    assert isinstance(got, ServiceError) and got.field == "env"


def test_concurrent_rest_steps_are_batched_and_counted(engine: Engine) -> None:
    import httpx

    from service.client import request_to_json
    from service.rest import create_app

    app = create_app(engine)
    reqs = [toy_request(sample=True, seed=s) for s in range(12)]
    want = [engine.act(r) for r in reqs]
    before = engine.stats.batched_steps

    async def run() -> tuple[list[httpx.Response], str]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            answers = await asyncio.gather(*(client.post("/v1/act", json=request_to_json(r))
                                             for r in reqs))
            return list(answers), (await client.get("/metrics")).text

    answers, metrics = asyncio.run(run())
    assert [a.status_code for a in answers] == [200] * 12
    assert [a.json()["action"] for a in answers] == [w.action for w in want]
    assert engine.stats.batched_steps - before == 12
    assert engine.stats.batches < 12  # some of the twelve ran together
    line = next(x for x in metrics.splitlines() if x.startswith("coexist_dynamic_batched_steps_total"))
    assert float(line.split()[-1]) == engine.stats.batched_steps
