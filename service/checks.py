"""A control step's request checked against the environment's declared interface.

Step 1 of :class:`service.engine.Engine`: every field of an :class:`~service.schema.ActRequest`
— mode, alias, the observations' lengths and values, the others' ids, histories and given goal
probabilities, version pins — is checked here before anything is resolved or loaded, and turned
into the arrays the networks read. A bad field is an :class:`~service.errors.InvalidRequestError`
naming it (HTTP 422 problem+json, gRPC INVALID_ARGUMENT).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy_store import errors as store_errors
from policy_store.entities import Environment, check_name
from policy_store.store import INT_MAX
from service.blending import Mode
from service.errors import InvalidRequestError
from service.schema import OtherAgent

GOAL_PROBS_TOLERANCE = 1e-3
"""How far given goal probabilities may sum from 1."""
MAX_ID_LENGTH = 128
"""The longest id of another agent."""


@dataclass(frozen=True)
class EnvInfo:
    """What a step needs of an environment's declaration, worked out once."""

    name: str
    goals: tuple[str, ...]
    index: dict[str, int]
    action_count: int
    task_shape: tuple[int, ...]
    interaction_shape: tuple[int, ...]
    interaction_size: int
    gi_steps: int
    gi_step_shape: tuple[int, ...]
    gi_step_size: int

    @classmethod
    def of(cls, env: Environment) -> EnvInfo:
        shapes = env.observation_shapes
        gi = tuple(shapes["goal_inference"])
        inter = tuple(shapes["interaction"])
        return cls(name=env.name, goals=tuple(env.goals),
                   index={g: i for i, g in enumerate(env.goals)}, action_count=env.action_count,
                   task_shape=tuple(shapes["task"]), interaction_shape=inter,
                   interaction_size=math.prod(inter), gi_steps=gi[0], gi_step_shape=gi[1:],
                   gi_step_size=math.prod(gi[1:]))




MODES = {m.value: m for m in Mode}
"""The blending modes by name (the engine's fast path for a valid mode)."""


def check_mode(value: str) -> Mode:
    try:
        return Mode(value)
    except ValueError:
        raise InvalidRequestError(
            f"unknown mode {value!r}; known: {', '.join(m.value for m in Mode)}", "mode") from None


def check_alias(value: str) -> str:
    try:
        return check_name(value, "alias")
    except store_errors.InvalidInputError as exc:
        raise InvalidRequestError(str(exc), "alias") from None


def check_vector(values: Any, shape: Sequence[int], field_name: str) -> np.ndarray:
    """A finite float32 vector of exactly prod(shape) values."""
    if type(values) is np.ndarray and values.dtype == np.float32 and values.ndim == 1:
        arr = values  # an in-process caller's array, or the REST fast path's
    else:
        try:
            arr = np.asarray(values, dtype=np.float32)
        except (TypeError, ValueError):
            raise InvalidRequestError(f"{field_name}: must be a list of numbers",
                                      field_name) from None
    want = math.prod(shape)
    if arr.size != want or (arr.ndim != 1 and tuple(arr.shape) != tuple(shape)):
        dims = "×".join(map(str, shape))
        raise InvalidRequestError(
            f"{field_name}: expected {want} values ({dims}, flat row-major), got {arr.size}",
            field_name)
    if not np.isfinite(arr).all():
        raise InvalidRequestError(f"{field_name}: holds NaN or infinity", field_name)
    return np.ascontiguousarray(arr.reshape(-1))


def beliefs(info: EnvInfo, others: Sequence[OtherAgent]) -> tuple[np.ndarray, list[int], Any]:
    """Each other agent's goal distribution as far as the request gives it, (n, G) float64;
    the indices of those whose goal the GI model must infer, and their histories (k, steps·size)
    float32 (None when there are none)."""
    goals, index = info.goals, info.index
    out = np.zeros((len(others), len(goals)))
    inferred: list[int] = []
    for i, o in enumerate(others):
        given = (o.history is not None) + (o.goal is not None) + (o.goal_probs is not None)
        if given != 1:
            raise InvalidRequestError(
                f"others[{i}]: give exactly one of history, goal or goal_probs "
                f"(got {given})", f"others[{i}]")
        if o.goal is not None:
            k = index.get(o.goal) if isinstance(o.goal, str) else None
            if k is None:
                raise InvalidRequestError(
                    f"others[{i}].goal: unknown goal {o.goal!r} for {info.name}",
                    f"others[{i}].goal")
            out[i, k] = 1.0
        elif o.goal_probs is not None:
            out[i] = goal_vector(o.goal_probs, index, f"others[{i}].goal_probs")
        else:
            inferred.append(i)
    if not inferred:
        return out, inferred, None
    steps, size = info.gi_steps, info.gi_step_size
    # Fast path: every history converts as one block; a block that does not is checked agent
    # by agent and step by step, so that the error names the agent and the step.
    try:
        block = np.asarray([others[i].history for i in inferred], dtype=np.float32)
    except (TypeError, ValueError):
        block = None
    if (block is not None and block.size == len(inferred) * steps * size
            and block.ndim >= 3 and block.shape[1] == steps and np.isfinite(block).all()):
        return out, inferred, block.reshape(len(inferred), steps * size)
    gi_shape = (steps, *info.gi_step_shape)
    rows = [check_history(others[i].history, gi_shape, f"others[{i}].history") for i in inferred]
    return out, inferred, np.stack(rows)


def interaction_views(info: EnvInfo, others: Sequence[OtherAgent]) -> np.ndarray:
    """The others' interaction views as one (n, size) float32 block, each checked."""
    size = info.interaction_size
    if not others:
        return np.zeros((0, size), dtype=np.float32)
    try:
        block = np.asarray([o.observation for o in others], dtype=np.float32)
    except (TypeError, ValueError):
        block = None
    if (block is not None and block.size == len(others) * size
            and (block.ndim == 2 or block.shape[1:] == info.interaction_shape)
            and np.isfinite(block).all()):
        return block.reshape(len(others), size)
    return np.stack([check_vector(o.observation, info.interaction_shape, f"others[{i}].observation")
                     for i, o in enumerate(others)])


def check_history(values: Any, gi_shape: Sequence[int], field_name: str) -> np.ndarray:
    steps = gi_shape[0]
    if values is None or len(values) != steps:
        got = "none" if values is None else len(values)
        raise InvalidRequestError(
            f"{field_name}: expected the last {steps} observations, oldest first, got {got}",
            field_name)
    # Fast path: the steps convert as one block; only a block that fails is checked step by
    # step, so the error names the step.
    try:
        block = np.asarray(values, dtype=np.float32).reshape(steps, -1)
    except (TypeError, ValueError):
        block = None
    if block is not None and block.shape[1] == math.prod(gi_shape[1:]) and np.isfinite(block).all():
        return block.reshape(-1)
    return np.concatenate([check_vector(v, gi_shape[1:], f"{field_name}[{k}]")
                           for k, v in enumerate(values)])


def goal_vector(probs: Mapping[str, float], index: Mapping[str, int], field_name: str
                 ) -> list[float]:
    """The caller's goal probabilities as a row in the environment's goal order, normalised."""
    if not isinstance(probs, Mapping) or not probs:
        raise InvalidRequestError(f"{field_name}: must map goals to probabilities", field_name)
    row = [0.0] * len(index)
    for goal, p in probs.items():
        k = index.get(goal) if isinstance(goal, str) else None
        if k is None:
            raise InvalidRequestError(f"{field_name}: unknown goal {goal!r}", field_name)
        if isinstance(p, bool) or not isinstance(p, int | float) or not math.isfinite(p) or p < 0:
            raise InvalidRequestError(
                f"{field_name}: probability of {goal!r} must be a finite number ≥ 0, got {p!r}",
                field_name)
        row[k] = float(p)
    total = math.fsum(row)
    if abs(total - 1.0) > GOAL_PROBS_TOLERANCE:
        raise InvalidRequestError(f"{field_name}: probabilities sum to {total:.6g}, not 1",
                                  field_name)
    return [p / total for p in row]


def check_ids(others: Sequence[OtherAgent]) -> None:
    seen: set[str] = set()
    for i, o in enumerate(others):
        if not isinstance(o.id, str) or not o.id or len(o.id) > MAX_ID_LENGTH:
            raise InvalidRequestError(
                f"others[{i}].id: must be a non-empty string of at most {MAX_ID_LENGTH} characters",
                f"others[{i}].id")
        if o.id in seen:
            raise InvalidRequestError(f"others[{i}].id: duplicate id {o.id!r}", f"others[{i}].id")
        seen.add(o.id)


def check_pins(versions: Mapping[str, Any] | None, goals: Sequence[str]) -> dict[str, Any]:
    if versions is None:
        return {}
    if not isinstance(versions, Mapping):
        raise InvalidRequestError("versions: must be an object", "versions")
    unknown = set(versions) - {"task", "interaction", "goal_inference"}
    if unknown:
        raise InvalidRequestError(f"versions: unknown key(s) {sorted(unknown)}", "versions")
    out: dict[str, Any] = {}
    for key in ("task", "goal_inference"):
        if versions.get(key) is not None:
            out[key] = version_number(versions[key], f"versions.{key}")
    inter = versions.get("interaction")
    if inter is not None:
        if not isinstance(inter, Mapping):
            raise InvalidRequestError("versions.interaction: must map goals to versions",
                                      "versions.interaction")
        for goal, number in inter.items():
            if goal not in goals:
                raise InvalidRequestError(f"versions.interaction: unknown goal {goal!r}",
                                          "versions.interaction")
            out.setdefault("interaction", {})[goal] = version_number(
                number, f"versions.interaction.{goal}")
    return out


def version_number(value: Any, field_name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= INT_MAX:
        raise InvalidRequestError(f"{field_name}: must be a version number from 1 to "
                                  f"{INT_MAX}", field_name)
    return value
