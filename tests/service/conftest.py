"""A toy store with random-weight policies for every kind, and an engine over it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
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


@pytest.fixture
def toy_store(tmp_path: Path) -> Iterator[PolicyStore]:
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'svc.sqlite'}", str(tmp_path / "art"),
                             check_schema=False)
    store.upgrade()
    populate(store)
    yield store
    store.close()


@pytest.fixture
def engine(toy_store: PolicyStore) -> Iterator[Engine]:
    eng = Engine(toy_store, ServiceSettings(reload_interval_s=0.05))
    yield eng
    eng.stop()
