"""Does a cooking task critic see the value of a handover? The check behind the impact reward.

An interaction policy is paid ``r^j_t + V^j(s_{t+1}) − V^j(s_t)`` (``trainer.impact``), so it learns
to hand over an ingredient only if the partner's task critic ``V^j`` values the state after the
handover above the state before it. This check builds, for many interaction-scenario resets, the
pair of states that differ only in where the helped ingredient lies — on a counter only the left
agent reaches (where the scenario puts it), or moved onto a free shared counter (x = 3, where a
helper would put it) — and compares the critic's values.

    .venv/bin/python -m experiments.critic_check cooking/task/bread_carrot@1 \\
        --database-url sqlite:///runs/cooking/store.db --artifact-root runs/cooking/artifacts

A critic trained only on layouts where everything is reachable never saw the first kind of
state; docs/reports/2026-12-training-sittings.md has what this found. ``--calibrate`` applies
the remedy interaction jobs apply (``trainer.calibration``: the critic fitted on Monte-Carlo
returns of its own frozen policy's interaction episodes, the left agent still or acting at random)
and checks again.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from policy_store.networks.numpy_forward import FastNetwork
from policy_store.store import PolicyStore
from trainer import envs
from trainer.calibration import CalibrationConfig, calibrate_critic
from trainer.envs import cooking


def handover_pairs(goal: str, seeds: range, left_goal: str = "tomato_lettuce"
                   ) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each interaction-scenario reset, agent_1's task view with the helped ingredient where
    the scenario put it (a counter only the left agent reaches) and with it moved onto a free
    shared counter, everything else equal."""
    env = envs.make("cooking", n_agents=2, scenario="interaction")
    needs = set(cooking.RECIPES[goal])
    shared = sorted(cooking.LEFT_REACH & cooking.RIGHT_REACH)
    goals = [left_goal, goal]
    pairs = []
    for seed in seeds:
        env.reset(seed=seed, options={"goals": goals})
        layout = env.layout()
        items = list(layout["items"])
        helped = [k for k, (name, xy) in enumerate(items)
                  if name in needs and cooking._cell(*xy) in cooking.LEFT_ONLY]
        taken = {cooking._cell(*xy) for _, xy in items}
        free = [c for c in shared if c not in taken]
        if not helped or not free:
            continue
        before = env.task_observation("agent_1").copy()
        moved = list(items)
        moved[helped[0]] = (items[helped[0]][0], cooking._xy(free[0]))
        env.reset(seed=seed, options={"goals": goals, "positions": layout["agents"], "items": moved})
        pairs.append((before, env.task_observation("agent_1").copy()))
    return pairs


def handover_values(critic: FastNetwork, goal: str, seeds: range) -> dict[str, Any]:
    """The critic's values before and after the handover, over :func:`handover_pairs`."""
    pairs = handover_pairs(goal, seeds)
    b = np.array([critic.value(before) for before, _ in pairs])
    a = np.array([critic.value(after) for _, after in pairs])
    return {"goal": goal, "layouts": len(b), "value_unreachable": float(b.mean()),
            "value_handed_over": float(a.mean()), "mean_impact_of_handover": float((a - b).mean()),
            "share_valued_higher_after": float((a > b).mean())}


def main(argv: list[str] | None = None) -> None:
    """Print the check for one stored cooking task policy as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("ref", help="a right-room task policy, e.g. cooking/task/bread_carrot@1")
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--artifact-root", required=True)
    parser.add_argument("--layouts", type=int, default=100, help="interaction-scenario resets to try")
    defaults = CalibrationConfig()
    parser.add_argument("--calibrate", action="store_true",
                        help="also calibrate the critic as interaction jobs do (trainer.calibration: "
                             f"{defaults.still_episodes} interaction episodes with the left agent "
                             f"still, {defaults.random_episodes} with it random) and check again")
    args = parser.parse_args(argv)
    store = PolicyStore.open(args.database_url, args.artifact_root)
    try:
        loaded = store.load(args.ref)
        goal = store.get_version(args.ref).policy.goal
    finally:
        store.close()
    critic = FastNetwork(loaded.spec, loaded.tensors)
    out: dict[str, Any] = {"trained": handover_values(critic, goal, range(args.layouts))}
    if args.calibrate:
        fitted, done = calibrate_critic("cooking", goal, loaded.spec, loaded.tensors,
                                        {"scenario": "interaction"}, defaults, seed=1)
        out["calibrated"] = {**handover_values(fitted, goal, range(args.layouts)), **done}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
