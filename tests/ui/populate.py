"""A store for the console's tests and screenshots: a freshly trained tiny plan, cooking policies, reports."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from policy_store.artifacts import encode_safetensors
from policy_store.networks import init_tensors, parse_spec
from policy_store.store import PolicyStore
from trainer.architecture import paper_spec

REPO = Path(__file__).resolve().parents[2]
FOCAL_GOAL = "cucumber_onion"


def store_env(root: Path) -> dict[str, str]:
    """The environment variables that point `coexist` at the store under ``root``."""
    return {**os.environ, "COEXIST_DATABASE_URL": f"sqlite:///{root / 'store.sqlite'}",
            "COEXIST_ARTIFACT_ROOT": str(root / "artifacts"), "COEXIST_REPORTS_DIR": str(root / "reports"),
            "PYTHONPATH": str(REPO)}


def _random_policy(store: PolicyStore, kind: str, goal: str, seed: int, spec_env: dict[str, object]) -> None:
    shapes: dict[str, list[int]] = spec_env["observation_shapes"]  # type: ignore[assignment]
    spec = paper_spec(kind, shapes[kind], action_count=int(spec_env["action_count"]),  # type: ignore[call-overload]
                      goal_count=len(spec_env["goals"]))  # type: ignore[arg-type]
    weights = encode_safetensors(init_tensors(parse_spec(spec), seed))
    store.register("cooking", kind, goal, weights, spec, actor="console-tests", aliases=["production"],
                   metadata={"note": "random weights for the console tests"})


def register_cooking(store: PolicyStore) -> None:
    """The cooking environment, a task policy for agent_0's recipe, a GI model and the right room's
    interaction policies — random weights, all aliased production."""
    from trainer import envs
    from trainer.envs.cooking import RIGHT_GOALS

    cooking = envs.make("cooking").spec().as_dict()
    store.register_environment(cooking["name"], cooking["observation_shapes"], cooking["action_count"],
                               cooking["goals"], cooking["options"], actor="console-tests")
    _random_policy(store, "task", FOCAL_GOAL, 1, cooking)
    _random_policy(store, "goal_inference", "", 2, cooking)
    for i, goal in enumerate(RIGHT_GOALS):
        _random_policy(store, "interaction", goal, 10 + i, cooking)


def populate(root: Path) -> dict[str, str]:
    """Train the tiny plan into a fresh store under ``root``, add cooking policies, reports and tokens.

    ``particle/task/a0`` gets a second version (production stays on @1). Returns the tokens' secrets
    by name (``reader``: read; ``writer``: read and write).
    """
    env = store_env(root)
    subprocess.run([sys.executable, "-m", "service.cli", "store", "upgrade"], env=env, cwd=root, check=True,
                   capture_output=True)
    subprocess.run([sys.executable, "-m", "service.cli", "train", str(REPO / "trainer/plans/tiny.toml")],
                   env=env, cwd=root, check=True, capture_output=True)
    from trainer.evaluate import EpisodeResult, Scenario, write_report

    store = PolicyStore.open(env["COEXIST_DATABASE_URL"], env["COEXIST_ARTIFACT_ROOT"])
    try:
        register_cooking(store)
        # A second version of one freshly trained policy (its weights nudged): an alias to move.
        first = store.load("particle/task/a0@1")
        nudged = {k: v + np.float32(1e-3) for k, v in first.tensors.items()}
        store.register("particle", "task", "a0", encode_safetensors(nudged), first.version.spec,
                       actor="console-tests", metadata={**first.version.metadata, "note": "nudged copy"})
        tokens = {name: store.create_token(name, scopes, actor="console-tests")[1]
                  for name, scopes in (("reader", ["read"]), ("writer", ["read", "write"]))}
    finally:
        store.close()
    for k, (name, bump) in enumerate((("particle-2-agents", 0.0), ("particle-2-agents-rerun", 0.15))):
        scenario = Scenario("particle", 2, (("a0", "e4"),))
        results = [EpisodeResult(method, seed, ("a0", "e4"), focal_completed=(seed + m) % 2 == 0,
                                 others_completed=min(1.0, 0.3 + 0.2 * m + bump),
                                 focal_reward=-5.0 + m + seed,
                                 team_reward=-12.0 + 2 * m + seed + k, steps=10,
                                 gi_hits=[float(b % 2) for b in range(10)], gi_counts=[1] * 10)
                   for m, method in enumerate(("entropy", "equal", "task")) for seed in (0, 1, 2)]
        write_report(root / "reports" / name, scenario, results)
    return tokens
