"""Fixtures of the trainer tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from policy_store.store import PolicyStore
from tests.trainer.helpers import register_random_particle
from trainer import envs

GOALS = ("a0", "e4")


@pytest.fixture
def particle_store(tmp_path: Path) -> Iterator[PolicyStore]:
    """A particle store of random-weight policies: task and interaction for a0 and e4, GI and
    the joint a0+e4, aliased production."""
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'ev.sqlite'}", str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    spec = envs.make("particle").spec()
    store.register_environment(spec.name, {k: list(v) for k, v in spec.observation_shapes.items()},
                               spec.action_count, spec.goals, spec.options, actor="t")
    for i, goal in enumerate(GOALS):
        register_random_particle(store, "task", goal, 10 + i)
        register_random_particle(store, "interaction", goal, 20 + i)
    register_random_particle(store, "goal_inference", "", 30)
    register_random_particle(store, "joint", "a0+e4", 40)
    yield store
    store.close()
