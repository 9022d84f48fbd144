"""One agent's view of a coexist environment, the learner's side of every training job.

The learner controls one agent; every other agent acts from a supplied callable (a frozen task
policy, ``policy_store.networks.numpy_forward.PolicyActor``) or, without one, takes the neutral
action ``a_0`` (0, stay).
What the learner observes (its task view, or its interaction view paired with one other agent) and
what it is rewarded with (a :class:`RewardSignal`) are chosen per job, so one PPO loop trains task
policies (:class:`TaskReward`), interaction policies (``trainer.impact.ImpactReward``) and the joint
baseline (:class:`JointReward`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

Actor = Callable[[np.ndarray], int]
"""A partner's policy: its task observation → its action."""

NEUTRAL_ACTION = 0
"""The paper's a_0, the action that does not change the world (stay), in every environment."""


@dataclass(frozen=True)
class RewardStep:
    """The learner's reward for one step and whether its episode ended, as its reward defines it."""

    reward: float
    terminated: bool
    truncated: bool
    completed: bool


class RewardSignal(Protocol):
    """What the learner is trained on: computed from the env's per-agent rewards each step."""

    finish_episode: bool
    """Keep stepping the others after the learner has left, adding their rewards to its last step."""

    def reset(self, env: Any) -> None:
        """A new episode started."""
        ...

    def step(self, env: Any, rewards: Mapping[str, float], terminations: Mapping[str, bool],
             truncations: Mapping[str, bool], infos: Mapping[str, dict[str, Any]]) -> RewardStep:
        """The learner's reward after the env's step."""
        ...


class TaskReward:
    """The agent's own reward: a task policy's signal."""

    finish_episode = False

    def __init__(self, agent: str) -> None:
        self.agent = agent

    def reset(self, env: Any) -> None:
        """Nothing to remember between steps."""

    def step(self, env: Any, rewards: Mapping[str, float], terminations: Mapping[str, bool],
             truncations: Mapping[str, bool], infos: Mapping[str, dict[str, Any]]) -> RewardStep:
        """The agent's reward and its own end of episode."""
        a = self.agent
        return RewardStep(float(rewards.get(a, 0.0)), bool(terminations.get(a, False)),
                          bool(truncations.get(a, False)), bool(infos.get(a, {}).get("completed", False)))


class JointReward:
    """The sum of all agents' rewards: the joint baseline's signal. ``completed`` means every
    agent completed its task."""

    finish_episode = True

    def __init__(self, learner: str) -> None:
        self.learner = learner
        self._completed: dict[str, bool] = {}

    def reset(self, env: Any) -> None:
        """Forget which agents completed."""
        self._completed = {a: False for a in env.possible_agents}

    def step(self, env: Any, rewards: Mapping[str, float], terminations: Mapping[str, bool],
             truncations: Mapping[str, bool], infos: Mapping[str, dict[str, Any]]) -> RewardStep:
        """All rewards summed; the episode ends when every agent is done."""
        for agent, info in infos.items():
            self._completed[agent] = self._completed.get(agent, False) or bool(info.get("completed"))
        over = not env.agents
        truncated = over and any(truncations.values())
        return RewardStep(float(sum(rewards.values())), over and not truncated, truncated,
                          all(self._completed.values()))


class SingleAgentView:
    """A coexist ParallelEnv seen by one learning agent; implements ``trainer.ppo.LearnerEnv``."""

    def __init__(
        self,
        env: Any,
        reward: RewardSignal,
        *,
        learner: str = "agent_0",
        paired_with: str | None = None,
        partners: Mapping[str, Actor] | None = None,
        reset_options: Callable[[np.random.Generator], dict[str, Any]] | None = None,
    ) -> None:
        if learner not in env.possible_agents:
            raise ValueError(f"learner {learner!r} is not an agent of the env: {env.possible_agents}")
        if paired_with is not None and paired_with not in env.possible_agents:
            raise ValueError(f"paired_with {paired_with!r} is not an agent of the env")
        self.env = env
        self.reward = reward
        self.learner = learner
        self.paired_with = paired_with
        self.partners = dict(partners or {})
        self.reset_options = reset_options
        view = "task" if paired_with is None else "interaction"
        self.observation_shape = tuple(env.spec().observation_shapes[view])
        self.action_count = int(env.action_space(learner).n)
        self._rng = np.random.default_rng()
        self._obs: dict[str, np.ndarray] = {}

    def _observe(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if self.paired_with is None:
            return np.asarray(obs[self.learner])
        try:
            return np.asarray(self.env.interaction_observation(self.learner, self.paired_with))
        except ValueError:  # one of the pair has left: only a terminal state, never bootstrapped
            return np.asarray(obs[self.learner])

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode (``seed`` seeds the env and the goal sampling on the first call)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = self.reset_options(self._rng) if self.reset_options else None
        obs, _ = self.env.reset(seed=seed, options=options)
        self._obs = dict(obs)
        self.reward.reset(self.env)
        return self._observe(obs)

    def _others_actions(self) -> dict[str, int]:
        actions = {}
        for agent in self.env.agents:
            if agent != self.learner:
                actor = self.partners.get(agent)
                actions[agent] = NEUTRAL_ACTION if actor is None else actor(self._obs[agent])
        return actions

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """The learner acts, the others act from their policies, the reward signal scores it."""
        actions = self._others_actions()
        actions[self.learner] = int(action)
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self._obs.update(obs)
        result = self.reward.step(self.env, rewards, terms, truncs, infos)
        observation = self._observe(obs)
        reward, terminated, truncated = result.reward, result.terminated, result.truncated
        learner_gone = self.learner not in self.env.agents
        if learner_gone and not (terminated or truncated):
            if self.reward.finish_episode:
                reward, result = self._finish_without_learner(reward)
                terminated, truncated = result.terminated, result.truncated
            else:
                terminated = True
        info: dict[str, Any] = {"completed": result.completed}
        scored = infos.get(self.paired_with or self.learner)  # whose completion the reward reports
        if scored is not None and "subgoals_done" in scored:
            info["subgoals_done"] = scored["subgoals_done"]
        return observation, reward, terminated, truncated, info

    def _finish_without_learner(self, reward: float) -> tuple[float, RewardStep]:
        """Step the others to the episode's end; their rewards join the learner's last step."""
        result = RewardStep(0.0, False, False, False)
        while self.env.agents:
            obs, rewards, terms, truncs, infos = self.env.step(self._others_actions())
            self._obs.update(obs)
            result = self.reward.step(self.env, rewards, terms, truncs, infos)
            reward += result.reward
        return reward, RewardStep(reward, True, False, result.completed)
