"""PPO: GAE against hand-computed numbers, the entropy schedule, a corridor solved, seeded runs equal."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from trainer.architecture import paper_spec
from trainer.ppo import PPOConfig, compute_gae, ppo_loss, train


def test_gae_matches_hand_computed_values_with_a_terminal_step() -> None:
    # γ = 0.9, λ = 0.8 (γλ = 0.72); the episode ends with step 2, so last_value is ignored.
    # δ2 = 2 − 0.3 = 1.7                  A2 = 1.7
    # δ1 = 0 + 0.9·0.3 − 0.4 = −0.13       A1 = −0.13 + 0.72·1.7 = 1.094
    # δ0 = 1 + 0.9·0.4 − 0.5 = 0.86        A0 = 0.86 + 0.72·1.094 = 1.64768
    adv, ret = compute_gae(np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.4, 0.3]),
                           np.array([False, False, True]), last_value=9.0, gamma=0.9, gae_lambda=0.8)
    np.testing.assert_allclose(adv, [1.64768, 1.094, 1.7], rtol=1e-6)
    np.testing.assert_allclose(ret, [2.14768, 1.494, 2.0], rtol=1e-6)


def test_gae_bootstraps_the_segment_end_and_stops_at_episode_boundaries() -> None:
    # γ = 0.5, λ = 1: no done → A1 = 1 + 0.5·2 = 2, A0 = 1 + 0.5·A1 = 2.
    adv, _ = compute_gae(np.array([1.0, 1.0]), np.zeros(2), np.array([False, False]), 2.0, 0.5, 1.0)
    np.testing.assert_allclose(adv, [2.0, 2.0])
    # The first step ends an episode: nothing flows back into it.
    adv, _ = compute_gae(np.array([1.0, 1.0]), np.zeros(2), np.array([True, False]), 2.0, 0.5, 1.0)
    np.testing.assert_allclose(adv, [1.0, 2.0])


def test_table_1_defaults_and_the_entropy_schedule() -> None:
    c = PPOConfig()
    assert (c.gamma, c.gae_lambda, c.clip_coef, c.update_epochs, c.rollout_steps, c.buffer_size) == (
        0.99, 0.95, 0.2, 10, 2048, 4000)
    assert (c.learning_rate, c.value_coef, c.minibatch_size, c.max_grad_norm, c.weight_decay) == (
        3e-4, 0.25, 100, 0.3, 1e-4)
    assert c.entropy_coefficient(0, 0, 0) == pytest.approx(0.1)
    assert c.entropy_coefficient(2000, 10**6, 10**6) == pytest.approx(0.0505)  # counts episodes
    assert c.entropy_coefficient(4000, 0, 0) == pytest.approx(0.001)
    assert c.entropy_coefficient(10**6, 0, 0) == pytest.approx(0.001)
    steps = PPOConfig(entropy_anneal_unit="env_steps")
    assert steps.entropy_coefficient(10**6, 2000, 0) == pytest.approx(0.0505)
    assert PPOConfig(entropy_anneal_steps=0).entropy_coefficient(0, 0, 0) == 0.01  # c2


def test_config_rejects_bad_settings_by_name() -> None:
    with pytest.raises(ValueError, match="unknown ppo setting"):
        PPOConfig.from_dict({"gama": 0.9})
    with pytest.raises(ValueError, match="buffer_size"):
        PPOConfig(rollout_steps=100, buffer_size=50)


def test_clipped_objective_ignores_ratio_gains_beyond_the_clip() -> None:
    config = PPOConfig(normalize_advantages=False)
    logits = torch.log(torch.tensor([[0.9, 0.1]]))
    old = torch.log(torch.tensor([0.5]))  # ratio 1.8 for a positive advantage: clipped at 1.2
    terms = ppo_loss(logits, torch.zeros(1), torch.tensor([0]), old, torch.tensor([2.0]),
                     torch.zeros(1), config, entropy_coef=0.0)
    assert float(terms.pg_loss) == pytest.approx(-2.0 * 1.2)
    assert float(terms.clip_fraction) == 1.0


class Corridor:
    """Cells 0…5, start at 0; actions stay / right / left; +1 and the end at cell 5, −0.01 a step,
    truncated after 20 steps. The best return is 1 − 0.05 in 5 steps."""

    length = 6
    observation_shape = (6,)
    action_count = 3

    def __init__(self) -> None:
        self.position, self.t = 0, 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.length, dtype=np.float32)
        obs[self.position] = 1.0
        return obs

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.position, self.t = 0, 0
        return self._obs()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.position = min(self.length - 1, max(0, self.position + (0, 1, -1)[action]))
        self.t += 1
        done = self.position == self.length - 1
        reward = (1.0 if done else 0.0) - 0.01
        return self._obs(), reward, done, self.t >= 20 and not done, {"completed": done}


SMALL = PPOConfig(rollout_steps=256, buffer_size=512, update_epochs=4, minibatch_size=64,
                  entropy_anneal_steps=60, learning_rate=1e-3)


def _corridor_run(seed: int) -> Any:
    spec = paper_spec("task", (6,), action_count=3, hidden=(16, 16))
    return train(Corridor(), spec, SMALL, episodes=150, seed=seed)


def test_ppo_solves_the_corridor_within_150_episodes() -> None:
    result = _corridor_run(seed=3)
    summary = result.summary(last=30)
    assert summary["episodes"] == 150
    assert summary["final_completion_rate"] >= 0.9
    assert np.mean(result.episodes.lengths[-30:]) <= 9.0  # shortest path 5 steps; random walks rarely arrive
    assert result.updates[-1]["entropy_coef"] == pytest.approx(0.001)


def test_seeded_runs_are_reproducible() -> None:
    a, b = _corridor_run(seed=5), _corridor_run(seed=5)
    assert a.episodes.returns == b.episodes.returns
    for name, tensor in a.tensors().items():
        np.testing.assert_array_equal(tensor, b.tensors()[name])
    c = _corridor_run(seed=6)
    assert c.episodes.returns != a.episodes.returns
