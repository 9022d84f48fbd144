"""The impact reward of an interaction policy (the paper's §3.2).

The learner ``i`` acts next to a partner ``j`` that runs its frozen task policy for goal ``g``; the
learner is paid the change it causes in the partner's expected return,

    I_t = r^j_t + V^j_g(s_{t+1}) − V^j_g(s_t),

with ``V^j_g`` the critic of that same task policy, evaluated on the partner's own task view.

Choices (also in ``docs/training.md``):

- ``V^j_g(s_{t+1}) = 0`` when the partner's episode *terminates* at ``t`` (it finished its task):
  nothing is left to gain.
- When the partner's episode is *truncated* (the time limit), ``V^j_g(s_{t+1})`` is the critic's
  value of the final state, not 0: the task critic was itself trained with time-limit bootstrapping,
  so its values carry no "the clock runs out" drop, and zeroing it would hand the learner a large
  negative impact for something no action caused. The learner's own PPO then bootstraps its
  truncated final step as usual.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from policy_store.networks.numpy_forward import FastNetwork
from trainer.single_agent import RewardStep


def impact_reward(partner_reward: float, value_before: float, value_after: float,
                  partner_terminated: bool) -> float:
    """``r^j_t + V^j(s_{t+1}) − V^j(s_t)``, with ``V^j(s_{t+1}) = 0`` at a terminal state."""
    return partner_reward + (0.0 if partner_terminated else value_after) - value_before


def episode_impacts(partner_rewards: np.ndarray, partner_values: np.ndarray,
                    terminated: bool) -> np.ndarray:
    """Impacts of a whole recorded episode: ``partner_values`` holds ``V^j`` at ``s_0 … s_T``."""
    after = partner_values[1:].astype(np.float64).copy()
    if terminated:
        after[-1] = 0.0
    return partner_rewards + after - partner_values[:-1]


class ImpactReward:
    """The learner's reward signal in interaction training: the impact on ``partner``.

    The episode ends when the partner's does (its terminal and time limit are the learner's);
    ``completed`` is the partner's completion, the quantity interaction policies should raise.
    """

    finish_episode = False

    def __init__(self, partner: str, critic: FastNetwork) -> None:
        if "value" not in critic.spec.networks:
            raise ValueError("the impact reward needs the partner task policy's value network")
        self.partner = partner
        self.critic = critic
        self._value = 0.0

    def reset(self, env: Any) -> None:
        """Evaluate ``V^j(s_0)`` on the partner's first task view."""
        self._value = self.critic.value(env.task_observation(self.partner))

    def step(self, env: Any, rewards: Mapping[str, float], terminations: Mapping[str, bool],
             truncations: Mapping[str, bool], infos: Mapping[str, dict[str, Any]]) -> RewardStep:
        """``I_t`` for the step just taken."""
        p = self.partner
        terminated = bool(terminations.get(p, False))
        truncated = bool(truncations.get(p, False)) and not terminated
        after = 0.0 if terminated else self.critic.value(env.task_observation(p))
        reward = impact_reward(float(rewards.get(p, 0.0)), self._value, after, terminated)
        self._value = after
        return RewardStep(reward, terminated, truncated, bool(infos.get(p, {}).get("completed", False)))
