"""Does a cooking task critic see the value of a handover? The check behind the impact reward.

An interaction policy is paid ``r^j_t + V^j(s_{t+1}) − V^j(s_t)`` (``trainer.impact``), so it learns
to hand over an ingredient only if the partner's task critic ``V^j`` values the state after the
handover above the state before it. This check builds, for many interaction-scenario resets, the
pair of states that differ only in where the helped ingredient lies — on a counter only the left
agent reaches (where the scenario puts it), or moved onto a free shared counter (x = 3, where a
helper would put it) — and compares the critic's values.

    .venv/bin/python -m trainer.critic_check cooking/task/bread_carrot@1 \\
        --database-url sqlite:///runs/cooking/store.db --artifact-root runs/cooking/artifacts

A critic trained only on layouts where everything is reachable never saw the first kind of
state; docs/training-report.md has what this found. ``--calibrate`` tries the remedy: fit the critic
on Monte-Carlo returns of its own frozen policy's episodes in interaction layouts (the left agent
still, and acting at random) and in task layouts — policy evaluation of the same policy on the
states a helper brings about — and checks again.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from policy_store.networks import NetworkSpec, build_loaded_module
from policy_store.store import PolicyStore
from trainer import envs
from trainer.envs import cooking
from trainer.fast import FastNetwork, sample_action

CALIBRATION_EPISODES = {("interaction", "still"): 60, ("interaction", "random"): 120, ("task", "still"): 60}
"""``--calibrate``'s episodes: (scenario, what the left agent does) → how many."""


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


def calibration_data(policy: FastNetwork, goal: str, episodes: dict[tuple[str, str], int], seed: int,
                     gamma: float = 0.99, left_goal: str = "tomato_lettuce") -> tuple[np.ndarray, np.ndarray]:
    """agent_1's task views and discounted returns from episodes of its frozen ``policy``;
    ``episodes`` maps (scenario, helper: still | random) to how many."""
    rng = np.random.default_rng(seed)
    views: list[np.ndarray] = []
    returns: list[float] = []
    for k, ((scenario, helper), count) in enumerate(sorted(episodes.items())):
        env = envs.make("cooking", n_agents=2, scenario=scenario)
        for ep in range(count):
            env.reset(seed=seed * 1_000_003 + k * 100_003 + ep, options={"goals": [left_goal, goal]})
            rewards: list[float] = []
            while env.agents:
                view = env.task_observation("agent_1")
                views.append(view.copy())
                action, _ = sample_action(policy.logits(view), rng)
                helper_action = 0 if helper == "still" else int(rng.integers(cooking.N_ACTIONS))
                _, reward, term, trunc, _ = env.step({"agent_0": helper_action, "agent_1": action})
                rewards.append(float(reward["agent_1"]))
                if term["agent_1"] or trunc["agent_1"]:
                    break
            g, backwards = 0.0, []
            for r in reversed(rewards):
                g = r + gamma * g
                backwards.append(g)
            returns += backwards[::-1]
    return np.asarray(views, dtype=np.float32), np.asarray(returns, dtype=np.float32)


def fit_critic(spec: NetworkSpec, tensors: dict[str, np.ndarray], views: np.ndarray, returns: np.ndarray,
               *, epochs: int = 4, learning_rate: float = 3e-4, seed: int = 0
               ) -> tuple[FastNetwork, list[float]]:
    """The policy with its value network fitted to ``returns`` (mean-square error, Adam); the
    policy network is untouched. Also the mean loss of each epoch."""
    import torch

    torch.manual_seed(seed)
    # Copies: the built module's parameters are views of the arrays it is given, and Adam
    # updates them in place.
    module = build_loaded_module(spec, {k: np.array(v, copy=True) for k, v in tensors.items()})
    value = module.nets["value"]
    optimizer = torch.optim.Adam(value.parameters(), lr=learning_rate)
    x, y = torch.from_numpy(views), torch.from_numpy(returns)
    losses = []
    for _ in range(epochs):
        order, total = torch.randperm(len(x)), 0.0
        for start in range(0, len(x), 256):
            idx = order[start:start + 256]
            loss = ((value(x[idx]).squeeze(-1) - y[idx]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(x))
    fitted = {k: v.detach().numpy().copy() for k, v in module.state_dict_for_artifact().items()}
    return FastNetwork(spec, fitted), losses


def main(argv: list[str] | None = None) -> None:
    """Print the check for one stored cooking task policy as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("ref", help="a right-room task policy, e.g. cooking/task/bread_carrot@1")
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--artifact-root", required=True)
    parser.add_argument("--layouts", type=int, default=100, help="interaction-scenario resets to try")
    parser.add_argument("--calibrate", action="store_true",
                        help="also fit the critic on its policy's episodes ("
                             + ", ".join(f"{n} {scenario} with the left agent {helper}"
                                         for (scenario, helper), n in CALIBRATION_EPISODES.items())
                             + ") and check again")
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
        views, returns = calibration_data(critic, goal, CALIBRATION_EPISODES, seed=1)
        fitted, losses = fit_critic(loaded.spec, loaded.tensors, views, returns)
        out["calibrated"] = {**handover_values(fitted, goal, range(args.layouts)),
                             "samples": len(views), "epoch_mse": [round(v, 2) for v in losses]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
