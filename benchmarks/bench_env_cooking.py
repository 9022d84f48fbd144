"""Joint steps/s of the cooking kitchen with random actions, 2 and 4 agents, one process.

A joint step is one ``env.step`` with an action for every live agent, observations included;
episodes run to the step limit (random agents rarely deliver) and the resets are timed too.
Two action sources: actions drawn in advance (the environment's own cost) and
``action_space(agent).sample()`` per agent per step (what PettingZoo's test loops do). The three
views' per-call costs are recorded as well. Issue 3's target: 10,000 steps/s with 2 agents.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from benchmarks.common import percentiles, time_each, write_result
from trainer.envs import make

STEPS = 40_000
ROUNDS = 3
TARGET_2_AGENTS = 10_000


def _steps_per_second(n_agents: int, steps: int, sample: bool, seed: int) -> tuple[float, int]:
    """One timed run: (joint steps per second, episodes started)."""
    env = make("cooking", n_agents=n_agents)
    env.reset(seed=seed)
    for agent in env.possible_agents:
        env.action_space(agent).seed(seed)
    index = {agent: i for i, agent in enumerate(env.possible_agents)}
    drawn = np.random.default_rng(seed).integers(0, 5, size=(steps, n_agents)).tolist()
    episodes = 1
    t0 = time.perf_counter()
    for k in range(steps):
        if not env.agents:
            env.reset()
            episodes += 1
        if sample:
            actions = {a: env.action_space(a).sample() for a in env.agents}
        else:
            row = drawn[k]
            actions = {a: row[index[a]] for a in env.agents}
        env.step(actions)
    return steps / (time.perf_counter() - t0), episodes


def _figures_for(n_agents: int) -> dict[str, Any]:
    runs = [_steps_per_second(n_agents, STEPS, False, seed)[0] for seed in range(ROUNDS)]
    sampled = [_steps_per_second(n_agents, STEPS // 2, True, seed)[0] for seed in range(ROUNDS)]
    return {
        "steps_per_s": statistics.median(runs),
        "steps_per_s_runs": runs,
        "steps_per_s_with_space_sample": statistics.median(sampled),
        "steps_per_run": STEPS,
    }


def _view_costs(n_agents: int) -> dict[str, dict[str, float]]:
    env = make("cooking", n_agents=n_agents)
    env.reset(seed=0)
    for _ in range(5):
        env.step({a: 1 for a in env.agents})
    return {
        "task_observation": percentiles(time_each(lambda: env.task_observation("agent_0"), 2000)),
        "interaction_observation": percentiles(
            time_each(lambda: env.interaction_observation("agent_0", "agent_1"), 2000)
        ),
        "goal_inference_observation": percentiles(
            time_each(lambda: env.goal_inference_observation("agent_1"), 2000)
        ),
        "reset": percentiles(time_each(lambda: env.reset(), 500)),
    }


def main() -> None:
    """Measure, print and write ``benchmarks/results/env_cooking.json``."""
    figures: dict[str, Any] = {}
    for n_agents in (2, 4):
        figures[f"{n_agents}_agents"] = _figures_for(n_agents)
        print(
            f"   {n_agents} agents: {figures[f'{n_agents}_agents']['steps_per_s']:,.0f} joint steps/s "
            f"(with space.sample(): "
            f"{figures[f'{n_agents}_agents']['steps_per_s_with_space_sample']:,.0f})",
            flush=True,
        )
    figures["views_2_agents"] = _view_costs(2)
    figures["target_steps_per_s_2_agents"] = TARGET_2_AGENTS
    figures["meets_target"] = figures["2_agents"]["steps_per_s"] >= TARGET_2_AGENTS
    path = write_result("env_cooking", figures)
    print(f"   wrote {path}")


if __name__ == "__main__":
    main()
