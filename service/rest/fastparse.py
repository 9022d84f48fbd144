"""``/v1/act`` bodies parsed by orjson straight into the engine's request, numbers as numpy arrays.

pydantic-core validating ``list[float]`` builds and checks a Python float per number (a cooking
step with histories carries 22,000 of them) and leaves Python lists, which the engine must then
convert; orjson parses the same body in two-thirds of pydantic's time, and numpy turns each
number list into an array in one call (docs/service.md, "Speed"). This is a fast path only: it
accepts a body when every value has exactly the type the schema (``service.rest.models``) names
— strings, booleans, integers, number lists of the right nesting, no unknown keys — and
returns ``None`` for anything else, so that pydantic parses it as before and gives the same
answer or the same error (its lax coercions — ``"1.5"`` for a number, ``1`` for ``true`` —
included). The engine checks meaning (lengths, finiteness, goals) either way.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from service.schema import ActRequest, OtherAgent

_TOP = frozenset({"env", "goal", "observation", "others", "mode", "sample", "seed", "alias",
                  "versions", "explain"})
_OTHER = frozenset({"id", "observation", "history", "goal", "goal_probs"})
_NUMBER_KINDS = "fi"  # float64 or int64 arrays: every item was a JSON number (bools alone: 'b')


def _numbers(value: Any, ndim: int) -> np.ndarray | None:
    """A list of JSON numbers (``ndim`` 1) or of such lists (2) as a float32 array, else None."""
    if type(value) is not list:
        return None
    try:
        arr = np.array(value)
    except (ValueError, TypeError, OverflowError):  # ragged, or not numbers
        return None
    if arr.dtype.kind not in _NUMBER_KINDS or arr.ndim != ndim:  # [] is float64: accepted
        return None
    return arr.astype(np.float32)


def _optional_str(data: dict[str, Any], key: str) -> tuple[bool, str | None]:
    value = data.get(key)
    return (value is None or type(value) is str), value


def _other(item: Any) -> OtherAgent | None:
    if type(item) is not dict or not _OTHER.issuperset(item):
        return None
    ident, observation = item.get("id"), _numbers(item.get("observation"), 1)
    if type(ident) is not str or observation is None:
        return None
    history = item.get("history")
    if history is not None:
        history = _numbers(history, 2)
        if history is None:
            return None
    ok, goal = _optional_str(item, "goal")
    if not ok:
        return None
    probs = item.get("goal_probs")
    if probs is not None and (type(probs) is not dict or not all(
            type(p) is float or type(p) is int for p in probs.values())):
        return None
    return OtherAgent(ident, observation, history, goal, probs)


def parse_act(body: bytes) -> ActRequest | None:
    """The engine's request for a body that is plainly valid JSON of the schema; else None."""
    try:
        return request_from(orjson.loads(body))
    except orjson.JSONDecodeError:
        return None


def parse_batch(body: bytes) -> list[ActRequest] | None:
    """:func:`parse_act` for a ``{"requests": [...]}`` body: every item plainly valid, or None."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        return None
    if type(data) is not dict or data.keys() != {"requests"} or type(data["requests"]) is not list:
        return None
    out = []
    for item in data["requests"]:
        req = request_from(item)
        if req is None:
            return None
        out.append(req)
    return out


def request_from(data: Any) -> ActRequest | None:
    """One parsed request object as the engine's request, or None (see the module doc)."""
    if type(data) is not dict or not _TOP.issuperset(data) or data.get("versions") is not None:
        return None  # pins take the pydantic path (rare, and their errors are its)
    env, goal = data.get("env"), data.get("goal")
    if type(env) is not str or type(goal) is not str:
        return None
    observation = _numbers(data.get("observation"), 1)
    if observation is None:
        return None
    raw_others = data.get("others", [])
    if type(raw_others) is not list:
        return None
    others = []
    for item in raw_others:
        other = _other(item)
        if other is None:
            return None
        others.append(other)
    mode, sample, seed = data.get("mode", "entropy"), data.get("sample", True), data.get("seed")
    explain = data.get("explain", False)
    ok, alias = _optional_str(data, "alias")
    if (not ok or type(mode) is not str or type(sample) is not bool or type(explain) is not bool
            or not (seed is None or type(seed) is int)):
        return None
    return ActRequest(env=env, goal=goal, observation=observation, others=others, mode=mode,
                      sample=sample, seed=seed, alias=alias, explain=explain)
