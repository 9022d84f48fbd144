"""The REST fast path: exactly what pydantic would parse for plainly valid bodies, nothing else."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson
import pytest

from service.rest.fastparse import parse_act, parse_batch
from service.rest.models import ActRequestIn
from tests.service.helpers import assert_same_request


def _body(**changes: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "env": "toy", "goal": "red", "observation": [0.25, 1, -3.5e-3],
        "others": [{"id": "a", "observation": [1.0, 2.0], "goal_probs": {"red": 0.5, "blue": 1}},
                   {"id": "b", "observation": [0, 0.5], "history": [[1, 2], [3.5, 4]]},
                   {"id": "c", "observation": [], "goal": "red", "history": None}],
        "mode": "equal", "sample": False, "seed": 7, "alias": "staging", "explain": True}
    body.update(changes)
    return body


@pytest.mark.parametrize("body", [
    _body(),
    {"env": "toy", "goal": "red", "observation": [1.0]},  # defaults
    _body(others=[], seed=None, alias=None),
])
def test_plainly_valid_bodies_parse_as_pydantic_parses_them(body: dict[str, Any]) -> None:
    raw = orjson.dumps(body)
    fast = parse_act(raw)
    assert fast is not None
    assert isinstance(fast.observation, np.ndarray) and fast.observation.dtype == np.float32
    assert_same_request(fast, ActRequestIn.model_validate_json(raw).to_request())
    batch = parse_batch(orjson.dumps({"requests": [body, body]}))
    assert batch is not None and len(batch) == 2
    assert_same_request(batch[1], fast)


@pytest.mark.parametrize("raw", [
    b"{not json", b"[]", b'{"env": "toy", "goal": "red", "observation": [NaN]}',
    orjson.dumps(_body(observation=["1.5", 2.0])),        # pydantic coerces numeric strings
    orjson.dumps(_body(observation=[True, False])),       # and booleans
    orjson.dumps(_body(observation=[[1.0, 2.0]])),        # nesting is an error of pydantic's
    orjson.dumps(_body(seed=7.0)), orjson.dumps(_body(seed=True)), orjson.dumps(_body(sample=1)),
    orjson.dumps(_body(mode=None)), orjson.dumps(_body(others=None)), orjson.dumps(_body(env=3)),
    orjson.dumps(_body(extra=1)), orjson.dumps(_body(versions={"task": 2})),
    orjson.dumps(_body(others=[{"id": "a", "observation": [1.0], "colour": "red"}])),
    orjson.dumps(_body(others=[{"id": 1, "observation": [1.0]}])),
    orjson.dumps(_body(others=[{"id": "a", "observation": [1.0], "history": [[1.0], [1.0, 2.0]]}])),
    orjson.dumps(_body(others=[{"id": "a", "observation": [1.0], "history": [1.0, 2.0]}])),
    orjson.dumps(_body(others=[{"id": "a", "observation": [1.0], "goal_probs": {"red": True}}])),
    orjson.dumps(_body(others=[{"id": "a", "observation": [1.0], "goal": 5}])),
])
def test_anything_else_is_left_to_pydantic(raw: bytes) -> None:
    assert parse_act(raw) is None
    assert parse_batch(b'{"requests": [' + raw + b"]}") is None


def test_a_batch_needs_exactly_a_list_of_requests() -> None:
    good = orjson.dumps(_body())
    assert parse_batch(b'{"requests": [' + good + b"], \"x\": 1}") is None
    assert parse_batch(b'{"requests": {}}') is None
    assert parse_batch(b'{"requests": []}') == []
