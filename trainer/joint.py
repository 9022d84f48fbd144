"""The joint-reward baseline (the paper's §4): PPO on the sum of all agents' rewards.

The learner, ``agent_0``, pursues the first goal of one fixed combination; every other agent runs
its frozen task policy for its goal of the combination. Such a policy is only good for that
combination — a new set of goals needs a new run — so its training cost is part of the result:
the paper's scaling argument is that blending needs one task and one interaction policy per goal
(linear in goals), the joint learner one run per combination (``combination_count``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from policy_store.entities import JOINT_GOAL_SEPARATOR
from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
from trainer import envs
from trainer.checkpoint import Checkpoint
from trainer.ppo import PPOConfig, ProgressCallback, TrainResult, train
from trainer.single_agent import Actor, JointReward, SingleAgentView
from trainer.views import goal_sampler, goals_for


def parse_combination(goal: str) -> list[str]:
    """``"g0+g1"`` → ``["g0", "g1"]``: agent ``i`` pursues the ``i``-th goal."""
    parts = goal.split(JOINT_GOAL_SEPARATOR)
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"a joint goal names two or more goals joined by {JOINT_GOAL_SEPARATOR!r}: {goal!r}")
    return parts


def joint_view(env_name: str, combination: Sequence[str], task_policies: Mapping[str, FastNetwork],
               options: Mapping[str, Any], seed: int) -> SingleAgentView:
    """``agent_0`` learning on the team's summed reward; ``agent_i`` runs goal ``i``'s task policy."""
    opts = {k: v for k, v in options.items() if k != "goals"} | {"n_agents": len(combination)}
    env = envs.make(env_name, **opts)
    fixed = dict(zip(env.possible_agents, combination, strict=True))
    for agent, goal in fixed.items():
        if goal not in goals_for(env, agent):
            raise ValueError(f"{agent} of {env_name!r} cannot pursue {goal!r}")
    rng = np.random.default_rng([seed, 2])
    partners: dict[str, Actor] = {
        agent: PolicyActor(task_policies[goal], rng)
        for agent, goal in fixed.items() if agent != "agent_0"
    }
    return SingleAgentView(env, JointReward("agent_0"), learner="agent_0", partners=partners,
                           reset_options=goal_sampler(fixed)(env))


def combination_count(env_name: str, n_agents: int) -> int:
    """How many goal combinations ``n_agents`` agents can pursue: the runs a joint learner needs."""
    env = envs.make(env_name, n_agents=n_agents)
    return math.prod(len(goals_for(env, a)) for a in env.possible_agents)


def train_joint(env_name: str, goal: str, task_policies: Mapping[str, FastNetwork], spec: dict[str, Any],
                config: PPOConfig, *, options: Mapping[str, Any], episodes: int, seed: int,
                progress: ProgressCallback | None = None, checkpoint: Checkpoint | None = None,
                ) -> tuple[TrainResult, dict[str, Any]]:
    """Train the joint learner for one combination; the result and its training cost."""
    combination = parse_combination(goal)
    view = joint_view(env_name, combination, task_policies, options, seed)
    result = train(view, spec, config, episodes=episodes, seed=seed, progress=progress,
                   checkpoint=checkpoint)
    return result, joint_cost(env_name, goal, result)


def joint_cost(env_name: str, goal: str, result: TrainResult) -> dict[str, Any]:
    """What one combination's joint learner cost, beside how many combinations its team size has."""
    combination = parse_combination(goal)
    return {
        "combination": combination,
        "wall_time_s": round(result.wall_time_s, 3),
        "env_steps": result.env_steps,
        "episodes": len(result.episodes.returns),
        "combinations_for_this_team_size": combination_count(env_name, len(combination)),
    }
