"""Stores of random-weight policies shaped like the paper's environments, for benchmarks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from policy_store.artifacts import encode_safetensors
from policy_store.networks import init_tensors, parse_spec
from policy_store.store import PolicyStore
from service.schema import ActRequest, OtherAgent
from trainer.architecture import paper_spec

COOKING_RIGHT_GOALS = ("bread_tomato", "bread_carrot", "bread_banana", "bread_pepper")


def _register(store: PolicyStore, env: str, kind: str, goal: str, shapes: dict[str, list[int]],
              actions: int, goals: int, seed: int) -> None:
    view = {"task": "task", "interaction": "interaction", "goal_inference": "goal_inference"}[kind]
    # The paper (§3.5): MLPs in particle, one 3×3 convolution first in cooking and foraging.
    spec = paper_spec(kind, shapes[view], action_count=actions, goal_count=goals,
                      conv=env != "particle")
    weights = encode_safetensors(init_tensors(parse_spec(spec), seed))
    store.register(env, kind, goal, weights, spec, actor="bench", aliases=["production"])


def build_store(root: Path, env_name: str, interaction_goals: tuple[str, ...] | None = None,
                url: str | None = None) -> PolicyStore:
    """A migrated store (SQLite under ``root`` unless ``url`` names a database) with task,
    interaction and GI policies for ``env_name``; artifacts under ``root``."""
    from trainer import envs

    spec = envs.make(env_name).spec().as_dict()
    store = PolicyStore.open(url or f"sqlite:///{root / 'bench.sqlite'}", str(root / "artifacts"),
                             check_schema=False)
    store.upgrade()
    store.register_environment(spec["name"], spec["observation_shapes"], spec["action_count"],
                               spec["goals"], spec["options"], actor="bench")
    shapes, actions, goals = spec["observation_shapes"], spec["action_count"], spec["goals"]
    for i, goal in enumerate(goals):
        _register(store, env_name, "task", goal, shapes, actions, len(goals), i)
    for i, goal in enumerate(interaction_goals or goals):
        _register(store, env_name, "interaction", goal, shapes, actions, len(goals), 100 + i)
    _register(store, env_name, "goal_inference", "", shapes, actions, len(goals), 999)
    return store


def case_request(env_name: str, others: int, *, history: bool, seed: int = 0, as_lists: bool = False
                 ) -> ActRequest:
    """A request with random observations: the focal agent and ``others`` others.

    Observations are float32 arrays, as an in-process caller has them (``as_lists``: Python lists).
    """
    from trainer import envs

    shapes = envs.make(env_name).spec().observation_shapes
    rng = np.random.default_rng(seed)
    goals = envs.make(env_name).spec().goals

    def arr(size: int) -> Any:
        x = rng.uniform(0, 1, size).astype(np.float32)
        # As lists: three decimals, as a client would send them (grid layers are mostly 0/1).
        return np.round(x.astype(np.float64), 3).tolist() if as_lists else x

    def obs(view: str) -> Any:
        return arr(int(np.prod(shapes[view])))

    def gi_steps() -> list[Any]:
        return [arr(int(np.prod(shapes["goal_inference"][1:]))) for _ in range(shapes["goal_inference"][0])]

    people = [OtherAgent(f"other-{i}", obs("interaction"), history=gi_steps()) if history else
              OtherAgent(f"other-{i}", obs("interaction"),
                         goal_probs={g: 1 / len(goals) for g in goals})
              for i in range(others)]
    return ActRequest(env=env_name, goal=goals[0], observation=obs("task"), others=people,
                      sample=True, seed=seed)
