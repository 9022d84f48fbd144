"""Who learns what in each environment: the learner's env, its agent, its partners' goals.

A task policy for goal ``g`` is learnt by an agent that can pursue ``g`` (in the split kitchen the
right room's recipes belong to ``agent_1``; the left room's agent then stays put), alone unless the
room layout needs company. An interaction policy for ``g`` is learnt by ``agent_0`` paired with
``agent_1``, which pursues ``g`` with its frozen task policy. Every goal not fixed by the job is
drawn each episode, from the learner's seeded generator, among the goals its agent can pursue.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy_store.networks import view_for
from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
from trainer import envs
from trainer.impact import ImpactReward
from trainer.single_agent import Actor, SingleAgentView, TaskReward


def goals_for(env: Any, agent: str) -> tuple[str, ...]:
    """The goals ``agent`` can pursue in ``env`` (the kitchen's rooms differ; elsewhere all)."""
    per_agent = getattr(env, "goals_for", None)
    return tuple(per_agent(agent)) if per_agent is not None else tuple(env.goals)


def learner_agent(env_name: str, goal: str) -> str:
    """The agent that learns goal ``goal``'s task policy."""
    probe = envs.make(env_name, n_agents=2)
    for agent in probe.possible_agents:
        if goal in goals_for(probe, agent):
            return str(agent)
    raise ValueError(f"no agent of {env_name!r} can pursue goal {goal!r}; goals: {probe.goals}")


ResetOptions = Callable[[np.random.Generator], dict[str, Any]]


@dataclass(frozen=True)
class GoalDraw:
    """Reset options drawing every agent's goal: its fixed one, or one of its ``choices``.
    A class rather than a closure, so that a learner's env stays plain picklable data."""

    agents: tuple[str, ...]
    choices: tuple[tuple[str, ...], ...]
    fixed: tuple[tuple[str, str], ...]

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        fixed = dict(self.fixed)
        goals = [fixed.get(a) or c[int(rng.integers(len(c)))]
                 for a, c in zip(self.agents, self.choices, strict=True)]
        return {"goals": goals}


def goal_sampler(fixed: Mapping[str, str],
                 among: Collection[str] | None = None) -> Callable[[Any], ResetOptions]:
    """Reset options giving every agent its fixed goal, or one drawn among those it can pursue
    (and, with ``among``, only those in it: the goals that have a trained task policy)."""

    def bind(env: Any) -> ResetOptions:
        choices = tuple(tuple(g for g in goals_for(env, a) if among is None or g in among)
                        for a in env.possible_agents)
        for agent, c in zip(env.possible_agents, choices, strict=True):
            if not c and agent not in fixed:
                raise ValueError(f"{agent} can pursue none of the goals {sorted(among or ())}")
        return GoalDraw(tuple(env.possible_agents), choices, tuple(sorted(fixed.items())))

    return bind


def _agent_count(learner: str, options: Mapping[str, Any], at_least: int) -> int:
    index = int(learner.rsplit("_", 1)[1])
    return max(int(options.get("n_agents", 1)), index + 1, at_least)


def task_view(env_name: str, goal: str, options: Mapping[str, Any]) -> tuple[SingleAgentView, str]:
    """The learner's env for goal ``goal``'s task policy (partners, if any, stay put)."""
    learner = learner_agent(env_name, goal)
    opts = {k: v for k, v in options.items() if k != "goals"}
    opts["n_agents"] = _agent_count(learner, opts, 1)
    env = envs.make(env_name, **opts)
    view = SingleAgentView(env, TaskReward(learner), learner=learner,
                           reset_options=goal_sampler({learner: goal})(env))
    return view, learner


def interaction_view(env_name: str, goal: str, partner_task_policy: FastNetwork,
                     options: Mapping[str, Any], seed: int) -> SingleAgentView:
    """``agent_0`` paired with ``agent_1`` pursuing ``goal`` with its frozen task policy; the
    learner's reward is the impact on ``agent_1`` (``trainer.impact``)."""
    opts = {k: v for k, v in options.items() if k != "goals"}
    opts["n_agents"] = _agent_count("agent_1", opts, 2)
    env = envs.make(env_name, **opts)
    if goal not in goals_for(env, "agent_1"):
        raise ValueError(f"agent_1 of {env_name!r} cannot pursue {goal!r}: no interaction policy for it")
    rng = np.random.default_rng([seed, 1])
    partners: dict[str, Actor] = {"agent_1": PolicyActor(partner_task_policy, rng)}
    return SingleAgentView(env, ImpactReward("agent_1", partner_task_policy), learner="agent_0",
                           paired_with="agent_1", partners=partners,
                           reset_options=goal_sampler({"agent_1": goal})(env))


def observation_shape(env_name: str, kind: str) -> tuple[int, ...]:
    """The shape of the view a policy kind reads in ``env_name``."""
    return tuple(envs.make(env_name).spec().observation_shapes[view_for(kind)])
