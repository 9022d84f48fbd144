"""Foraging env speed: the PettingZoo wrapper beside raw ``lbforaging`` 2.0.0, side by side.

Both play the same pre-drawn random joint actions on the same configuration (8×8, 4 food of
levels 1–3, player levels 1–2, 400 steps, full sight), resetting whenever an episode ends; the
wrapper's figure includes its 4-layer grid views, rewards and infos. By default the wrapper skips
lbforaging's own flat vector observation, which it never reads (``lbf_flat_observation=False``);
the wrapper with that observation kept is measured too, as the wrapper's pure overhead. Rounds
alternate so that a noisy neighbour on the machine hits all three alike. Issue 3's target: the
wrapper keeps ≥ 70 % of raw lbforaging's steps/s with 2 agents.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from benchmarks.common import write_result

STEPS = 10_000
ROUNDS = 5
AGENT_COUNTS = (2, 5)
TARGET_RATIO = 0.70


def _raw_env(n_agents: int) -> Any:
    from lbforaging.foraging.environment import ForagingEnv

    return ForagingEnv(
        players=n_agents,
        min_player_level=1,
        max_player_level=2,
        min_food_level=1,
        max_food_level=3,
        field_size=(8, 8),
        max_num_food=4,
        sight=8,
        max_episode_steps=400,
        force_coop=False,
    )


def _run_raw(actions: np.ndarray) -> float:
    raw = _raw_env(actions.shape[1])
    raw.reset(seed=0)
    t0 = time.perf_counter()
    for row in actions:
        _, _, done, truncated, _ = raw.step(tuple(row.tolist()))
        if done or truncated:
            raw.reset()
    return len(actions) / (time.perf_counter() - t0)


def _run_wrapper(actions: np.ndarray, *, lbf_flat_observation: bool = False) -> float:
    from trainer import envs

    env = envs.make(
        "foraging", n_agents=actions.shape[1], lbf_flat_observation=lbf_flat_observation
    )
    agents = list(env.possible_agents)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for row in actions:
        env.step(dict(zip(agents, row.tolist(), strict=True)))
        if not env.agents:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def measure(n_agents: int) -> dict[str, Any]:
    """Alternating rounds of raw and wrapper; medians and their ratio."""
    actions = np.random.default_rng(n_agents).integers(0, 6, size=(STEPS, n_agents))
    raw, wrapped, kept = [], [], []
    for _ in range(ROUNDS):
        raw.append(_run_raw(actions))
        wrapped.append(_run_wrapper(actions))
        kept.append(_run_wrapper(actions, lbf_flat_observation=True))
    raw_med, wrapped_med = statistics.median(raw), statistics.median(wrapped)
    kept_med = statistics.median(kept)
    return {
        "agents": n_agents,
        "steps_per_round": STEPS,
        "rounds": ROUNDS,
        "raw_lbforaging_steps_per_s": round(raw_med),
        "coexist_foraging_steps_per_s": round(wrapped_med),
        "ratio": round(wrapped_med / raw_med, 3),
        "ratio_per_round": [round(w / r, 3) for w, r in zip(wrapped, raw, strict=True)],
        "coexist_foraging_with_lbf_flat_observation_steps_per_s": round(kept_med),
        "ratio_with_lbf_flat_observation": round(kept_med / raw_med, 3),
    }


def main() -> None:
    """Measure 2 and 5 agents and write ``benchmarks/results/env_foraging.json``."""
    figures: dict[str, Any] = {f"agents_{n}": measure(n) for n in AGENT_COUNTS}
    figures["target_ratio_2_agents"] = TARGET_RATIO
    figures["meets_target"] = figures["agents_2"]["ratio"] >= TARGET_RATIO
    path = write_result("env_foraging", figures)
    for n in AGENT_COUNTS:
        f = figures[f"agents_{n}"]
        print(
            f"foraging {n} agents: wrapper {f['coexist_foraging_steps_per_s']:,} steps/s, "
            f"raw lbforaging {f['raw_lbforaging_steps_per_s']:,} (ratio {f['ratio']}; "
            f"with lbforaging's flat observation kept "
            f"{f['coexist_foraging_with_lbf_flat_observation_steps_per_s']:,}, "
            f"ratio {f['ratio_with_lbf_flat_observation']})"
        )
    print(f"-> {path}")


if __name__ == "__main__":
    main()
