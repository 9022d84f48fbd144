"""The impact reward I_t = r^j_t + V^j(s_{t+1}) − V^j(s_t) on a hand-worked two-step episode."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from trainer.impact import ImpactReward, episode_impacts, impact_reward
from trainer.ppo import init_network
from trainer.views import interaction_view


def _linear_critic() -> FastNetwork:
    """V(x) = 1·x0 + 2·x1 + 0.5."""
    spec = parse_spec({"format": "coexist.network/1", "input_shape": [2], "activation": "tanh",
                       "networks": {"value": {"architecture": "mlp", "hidden": [], "output": 1}}})
    return FastNetwork(spec, {"value.output.weight": np.array([[1.0, 2.0]], np.float32),
                              "value.output.bias": np.array([0.5], np.float32)})


class ScriptedEnv:
    """The partner's task views s0, s1, s2 in turn."""

    def __init__(self, views: list[list[float]]) -> None:
        self.views = [np.array(v, np.float32) for v in views]
        self.t = 0

    def task_observation(self, agent: str) -> np.ndarray:
        return self.views[self.t]


def _run(terminal: bool) -> list[float]:
    # s0 = (1, 0): V = 1.5;  s1 = (0, 1): V = 2.5;  s2 = (1, 1): V = 3.5.
    env: Any = ScriptedEnv([[1, 0], [0, 1], [1, 1]])
    signal = ImpactReward("p", _linear_critic())
    signal.reset(env)
    out = []
    for t, (reward, last) in enumerate([(1.0, False), (3.0, True)]):
        env.t = t + 1
        step = signal.step(env, {"p": reward}, {"p": last and terminal}, {"p": last and not terminal},
                           {"p": {"completed": last and terminal}})
        out.append(step.reward)
        assert step.terminated == (last and terminal) and step.truncated == (last and not terminal)
    return out


def test_two_steps_ending_in_a_terminal_state() -> None:
    # I0 = 1 + 2.5 − 1.5 = 2.0; I1 = 3 + 0 (terminal) − 2.5 = 0.5.
    assert _run(terminal=True) == pytest.approx([2.0, 0.5])
    # Telescoping: the impacts sum to the partner's return minus its starting value.
    assert sum(_run(terminal=True)) == pytest.approx(1.0 + 3.0 - 1.5)


def test_a_truncated_end_keeps_the_critic_value() -> None:
    # I1 = 3 + V(s2) − V(s1) = 3 + 3.5 − 2.5 = 4.0 (the time limit is not a terminal state).
    assert _run(terminal=False) == pytest.approx([2.0, 4.0])


def test_the_array_form_agrees() -> None:
    impacts = episode_impacts(np.array([1.0, 3.0]), np.array([1.5, 2.5, 3.5]), terminated=True)
    np.testing.assert_allclose(impacts, [2.0, 0.5])
    assert impact_reward(1.0, 1.5, 2.5, partner_terminated=False) == 2.0


def test_interaction_view_pays_the_impact_on_the_partner_in_particle() -> None:
    spec = parse_spec({"format": "coexist.network/1", "input_shape": [4, 10, 10], "activation": "tanh",
                       "networks": {"policy": {"architecture": "mlp", "hidden": [8], "output": 5},
                                    "value": {"architecture": "mlp", "hidden": [8], "output": 1}}})
    module = init_network(spec, seed=0)
    critic = FastNetwork.from_module(spec, module)
    view = interaction_view("particle", "c2", critic, {"max_steps": 3}, seed=0)
    seen: list[dict[str, float]] = []
    original = view.reward.step

    def recording_step(env: Any, rewards: Any, *rest: Any) -> Any:
        seen.append(dict(rewards))
        return original(env, rewards, *rest)

    view.reward.step = recording_step  # type: ignore[method-assign]
    obs = view.reset(seed=1)
    assert obs.shape == (4, 10, 10)
    before = critic.value(view.env.task_observation("agent_1"))
    _, reward, terminated, truncated, _ = view.step(1)
    after = critic.value(view.env.task_observation("agent_1"))
    assert reward == pytest.approx(seen[0]["agent_1"] + after - before, abs=1e-6)
    assert seen[0]["agent_1"] != seen[0]["agent_0"]  # the partner's reward, not the learner's
    assert not terminated and not truncated
