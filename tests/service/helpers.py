"""What the service tests (and the deployment tests) share: the toy store's contents."""

from __future__ import annotations

from policy_store.store import PolicyStore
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
