"""The per-module loop of the Ray Serve comparison (benchmarks/bench_vs_ray_serve.py) answers what
the engine answers — the same blended probabilities (within 1e-6), action, task weight, goal
probabilities, weights and versions — so the benchmark compares two ways to compute one answer.
No Ray needed."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import orjson
import pytest

from benchmarks.bench_vs_ray_serve import CASES, ModuleLoop, case_body, zoo_store
from policy_store.store import PolicyStore
from service.client import request_to_json
from service.engine import Engine
from service.rest.models import ActRequestIn
from service.schema import ActRequest, OtherAgent
from tests.service.helpers import populate, toy_obs, toy_request

TOL = 1e-6


def _assert_same(want: dict[str, Any], got: dict[str, Any]) -> None:
    assert set(got) == set(want)
    np.testing.assert_allclose(got["probs"], want["probs"], rtol=0, atol=TOL)
    assert got["action"] == want["action"]
    assert got["task_weight"] == pytest.approx(want["task_weight"], abs=TOL)
    assert got["versions"] == want["versions"]
    assert got.get("skipped_goals") == want.get("skipped_goals")
    assert [o["id"] for o in got["others"]] == [o["id"] for o in want["others"]]
    for g, w in zip(got["others"], want["others"], strict=True):
        for key in ("goal_probs", "weights"):
            assert list(g[key]) == list(w[key])
            np.testing.assert_allclose(list(g[key].values()), list(w[key].values()), rtol=0, atol=TOL)


@pytest.fixture(scope="module")
def zoo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyStore]:
    store = zoo_store(tmp_path_factory.mktemp("zoo"))
    yield store
    store.close()


@pytest.mark.parametrize("case", list(CASES))
def test_the_loop_answers_as_the_engine_on_the_zoo(zoo: PolicyStore, case: str) -> None:
    body = case_body(case)
    req = ActRequestIn.model_validate_json(body).to_request()
    want = Engine(zoo).act(req).to_dict()
    got = ModuleLoop(zoo, [CASES[case][0]]).step(orjson.loads(body))
    _assert_same(want, got)
    assert want["task_weight"] < 1  # the interaction policies took part
    assert "goal_inference" in want["versions"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyStore]:
    tmp = tmp_path_factory.mktemp("toy")
    store = PolicyStore.open(f"sqlite:///{tmp / 'toy.sqlite'}", str(tmp / "art"), check_schema=False)
    store.upgrade()
    populate(store)
    yield store
    store.close()


@pytest.mark.parametrize("mode", ["entropy", "equal", "task"])
@pytest.mark.parametrize("sample", [False, True])
def test_every_belief_and_mode_on_a_toy_store(toy: PolicyStore, mode: str, sample: bool) -> None:
    base = toy_request()
    others = [*base.others, OtherAgent("c", toy_obs(6), goal="green")]
    engine, loop = Engine(toy), ModuleLoop(toy, ["toy"])
    for req in (ActRequest(**{**base.__dict__, "others": others, "mode": mode, "sample": sample,
                              "seed": 11}),
                ActRequest(**{**base.__dict__, "others": [], "mode": mode})):
        want = engine.act(req).to_dict()
        got = loop.step(orjson.loads(orjson.dumps(request_to_json(req))))
        _assert_same(want, got)
