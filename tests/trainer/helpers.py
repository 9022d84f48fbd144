"""What the trainer tests share: a one-step environment whose failing seeds are known, the small
PPO settings, spec and restart rule the restart, checkpoint and batch tests train with, and
random-weight particle policies."""

from __future__ import annotations

from typing import Any

import numpy as np

from policy_store.artifacts import encode_safetensors
from policy_store.networks import init_tensors, parse_spec
from policy_store.store import PolicyStore
from trainer import envs
from trainer.architecture import paper_spec
from trainer.ppo import PPOConfig
from trainer.restarts import RestartRule

SMALL = PPOConfig(rollout_steps=64, buffer_size=128, update_epochs=2, minibatch_size=32,
                  entropy_anneal_steps=20)


class Coin:
    """One-step episodes: action 1 completes the task unless the seed given to reset is in
    ``unlucky`` (there nothing completes), so which attempts fail is known in advance."""

    observation_shape = (2,)
    action_count = 2

    def __init__(self, unlucky: set[int]) -> None:
        self.unlucky = unlucky
        self.lucky = True

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.lucky = seed not in self.unlucky
        return np.array([1.0, 0.0], dtype=np.float32)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        done = bool(action == 1 and self.lucky)
        return (np.array([0.0, 1.0], dtype=np.float32), float(done), True, False,
                {"completed": done})


SPEC = paper_spec("task", (2,), action_count=2, hidden=(8, 8))
RULE = RestartRule(by_episode=100, min_completion=0.2, window=50, attempts=3)


def register_random_particle(store: PolicyStore, kind: str, goal: str, seed: int,
                             metadata: dict[str, object] | None = None) -> None:
    """A particle policy of random weights (scaled up, so policies are decisive and distinct)."""
    shapes = envs.make("particle").spec().observation_shapes
    view = {"task": "task", "joint": "task", "interaction": "interaction",
            "goal_inference": "goal_inference"}[kind]
    spec = paper_spec(kind, shapes[view], action_count=5, goal_count=35, conv=False, hidden=(16,))
    tensors = init_tensors(parse_spec(spec), seed)
    for name in tensors:  # random init is near uniform
        tensors[name] = tensors[name] * 4.0
    store.register("particle", kind, goal, encode_safetensors(tensors), spec, actor="t",
                   aliases=["production"], metadata=metadata)


def particle_seed_store(path: Any, seeds: tuple[int, ...], combos: tuple[tuple[str, ...], ...],
                        plan: str = "particle", without_joint: dict[int, str] | None = None
                        ) -> PolicyStore:
    """A particle store as a plan with several training seeds leaves it: for every seed, random
    task and interaction policies of every goal in ``combos``, a GI model and a joint learner per
    combination (but ``without_joint[seed]``), each version's seed and plan in its metadata."""
    store = PolicyStore.open(f"sqlite:///{path / 'seeds.sqlite'}", str(path / "art"), check_schema=False)
    store.upgrade()
    spec = envs.make("particle").spec()
    store.register_environment(spec.name, {k: list(v) for k, v in spec.observation_shapes.items()},
                               spec.action_count, spec.goals, spec.options, actor="t")
    goals = sorted({g for c in combos for g in c})
    for seed in seeds:
        meta: dict[str, object] = {"seed": seed, "plan": {"name": plan},
                                   "summary": {"wall_time_s": 36.0}}
        # Training curves: the task learners' return rises by 2 over 20 episodes, the interaction
        # learners' stays flat (up to the seed's noise).
        rising = {"curves": {"episode_return": [seed * 0.01 + 0.1 * e for e in range(20)]}}
        flat = {"curves": {"episode_return": [(-1) ** (e + seed) * 0.05 for e in range(20)]}}
        batched = {"seed_batch": {"seeds": list(seeds), "size": 2}}  # two seeds shared a process
        for i, goal in enumerate(goals):
            register_random_particle(store, "task", goal, 1000 * seed + i, meta | rising | batched)
            register_random_particle(store, "interaction", goal, 1000 * seed + 100 + i, meta | flat)
        register_random_particle(store, "goal_inference", "", 1000 * seed + 200, meta)
        for j, combo in enumerate(combos):
            name = "+".join(combo)
            if (without_joint or {}).get(seed) != name:
                register_random_particle(store, "joint", name, 1000 * seed + 300 + j, meta)
    return store
