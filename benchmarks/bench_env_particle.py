"""Particle env speed: joint steps/s with random actions, beside a minimal ``mpe2`` scenario.

Both run the same pre-drawn random actions through the PettingZoo parallel API in one process;
ours includes building every agent's 4×10×10 grid observation, rewards and infos. The reference is
an ``mpe2`` custom scenario with simple_spread's dynamics (colliding point masses, one landmark per
agent, distance rewards, vector observations); ``mpe2.simple_spread_v3`` itself (N agents, its
global reward and collision checks) is measured too. Issue 3's target: ≥ 7,000 joint steps/s
for 2 agents.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from benchmarks.common import write_result

STEPS = 20_000
ROUNDS = 3
AGENT_COUNTS = (2, 5)
TARGET_STEPS_PER_S = 7_000


def _mpe2_reference(n_agents: int) -> Any:
    """A parallel mpe2 env from a minimal scenario with simple_spread-like dynamics."""
    from mpe2._mpe_utils.core import Agent, Landmark, World
    from mpe2._mpe_utils.scenario import BaseScenario
    from mpe2._mpe_utils.simple_env import SimpleEnv, make_env
    from pettingzoo.utils.conversions import parallel_wrapper_fn

    class Scenario(BaseScenario):
        def make_world(self, n: int = 2) -> World:
            world = World()
            world.agents = [Agent() for _ in range(n)]
            for i, agent in enumerate(world.agents):
                agent.name, agent.collide, agent.silent, agent.size = f"agent_{i}", True, True, 0.15
            world.landmarks = [Landmark() for _ in range(n)]
            for i, landmark in enumerate(world.landmarks):
                landmark.name, landmark.collide, landmark.movable = f"landmark_{i}", False, False
            return world

        def reset_world(self, world: World, np_random: Any) -> None:
            for entity in world.agents + world.landmarks:
                entity.color = np.array([0.35, 0.35, 0.85])
                entity.state.p_pos = np_random.uniform(-1, 1, world.dim_p)
                entity.state.p_vel = np.zeros(world.dim_p)
            for agent in world.agents:
                agent.state.c = np.zeros(world.dim_c)

        def reward(self, agent: Agent, world: World) -> float:
            i = world.agents.index(agent)
            return -float(np.linalg.norm(agent.state.p_pos - world.landmarks[i].state.p_pos))

        def observation(self, agent: Agent, world: World) -> np.ndarray:
            others = [o.state.p_pos - agent.state.p_pos for o in world.agents if o is not agent]
            marks = [m.state.p_pos - agent.state.p_pos for m in world.landmarks]
            return np.concatenate([agent.state.p_vel, agent.state.p_pos, *marks, *others])

    class RawEnv(SimpleEnv):
        def __init__(self, n: int = 2, max_cycles: int = 50) -> None:
            scenario = Scenario()
            SimpleEnv.__init__(
                self, scenario=scenario, world=scenario.make_world(n), max_cycles=max_cycles
            )
            self.metadata["name"] = "coexist_mpe2_reference"

    return parallel_wrapper_fn(make_env(RawEnv))(n=n_agents)


def _run(par_env: Any, actions: np.ndarray) -> float:
    """Joint steps/s over ``actions`` (steps × agents), resetting whenever the episode ends."""
    agents = list(par_env.possible_agents)
    par_env.reset(seed=0)
    t0 = time.perf_counter()
    for row in actions:
        par_env.step(dict(zip(agents, row.tolist(), strict=True)))
        if not par_env.agents:
            par_env.reset()
    return len(actions) / (time.perf_counter() - t0)


def measure(n_agents: int) -> dict[str, Any]:
    """Interleaved rounds of ours and the reference; medians."""
    from trainer import envs

    actions = np.random.default_rng(n_agents).integers(0, 5, size=(STEPS, n_agents))
    from mpe2 import simple_spread_v3

    ours, reference, spread = [], [], []
    for _ in range(ROUNDS):
        ours.append(_run(envs.make("particle", n_agents=n_agents), actions))
        reference.append(_run(_mpe2_reference(n_agents), actions))
        spread.append(_run(simple_spread_v3.parallel_env(N=n_agents, max_cycles=50), actions))
    ours_med, ref_med = statistics.median(ours), statistics.median(reference)
    return {
        "agents": n_agents,
        "steps_per_round": STEPS,
        "rounds": ROUNDS,
        "coexist_particle_steps_per_s": round(ours_med),
        "mpe2_reference_steps_per_s": round(ref_med),
        "mpe2_simple_spread_v3_steps_per_s": round(statistics.median(spread)),
        "speedup_vs_mpe2": round(ours_med / ref_med, 2),
        "coexist_rounds": [round(x) for x in ours],
        "mpe2_rounds": [round(x) for x in reference],
        "simple_spread_rounds": [round(x) for x in spread],
    }


def main() -> None:
    """Measure 2 and 5 agents and write ``benchmarks/results/env_particle.json``."""
    figures: dict[str, Any] = {f"agents_{n}": measure(n) for n in AGENT_COUNTS}
    figures["target_steps_per_s_2_agents"] = TARGET_STEPS_PER_S
    figures["meets_target"] = (
        figures["agents_2"]["coexist_particle_steps_per_s"] >= TARGET_STEPS_PER_S
    )
    path = write_result("env_particle", figures)
    for n in AGENT_COUNTS:
        f = figures[f"agents_{n}"]
        print(
            f"particle {n} agents: {f['coexist_particle_steps_per_s']:,} steps/s "
            f"(mpe2 minimal scenario {f['mpe2_reference_steps_per_s']:,}, ×{f['speedup_vs_mpe2']}; "
            f"simple_spread_v3 {f['mpe2_simple_spread_v3_steps_per_s']:,})"
        )
    print(f"-> {path}")


if __name__ == "__main__":
    main()
