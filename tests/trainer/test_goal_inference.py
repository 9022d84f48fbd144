"""Goal inference: learning goals from labelled synthetic episodes, accuracy over episode time,
and recording real episodes goal-labelled."""

from __future__ import annotations

import numpy as np
import pytest

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from trainer.architecture import paper_spec
from trainer.envs import make
from trainer.goal_inference import (
    TIME_BINS,
    GIConfig,
    GoalDataset,
    accuracy_over_time,
    record_episodes,
    train_goal_inference,
)
from trainer.ppo import init_network


def _synthetic(episodes: int, length: int = 20, goals: int = 3, seed: int = 0) -> GoalDataset:
    """Goal g lights up block g of 4 features with a strength that grows over the episode, in
    unit noise: early steps are ambiguous, late ones clear — the shape of the paper's Fig. 9."""
    rng = np.random.default_rng(seed)
    rows, labels, times, ids = [], [], [], []
    for e in range(episodes):
        g = int(rng.integers(goals))
        for t in range(length):
            x = rng.standard_normal(4 * goals).astype(np.float32)
            x[4 * g:4 * g + 4] += 2.5 * t / length
            rows.append(x)
            labels.append(g)
            times.append(t / length)
            ids.append(e)
    return GoalDataset(np.stack(rows), np.array(labels), np.array(times, np.float32), np.array(ids))


def test_gi_learns_goals_and_its_accuracy_rises_over_the_episode() -> None:
    data = _synthetic(episodes=150)
    spec = paper_spec("goal_inference", (12,), action_count=5, goal_count=3)
    result = train_goal_inference(data, spec, GIConfig(epochs=15, batch_size=64), seed=0)
    acc = result.accuracy_by_time
    assert len(acc) == TIME_BINS and all(a is not None for a in acc)
    assert result.chance == pytest.approx(1 / 3)
    assert acc[0] is not None and acc[0] < 0.6          # little signal at the start
    assert min(a for a in acc[6:] if a is not None) >= 0.9  # clear by the end
    assert result.validation_accuracy > 0.7
    assert result.loss_curve[-1] < result.loss_curve[0]
    assert set(result.tensors()) == {"goal.hidden.0.weight", "goal.hidden.0.bias", "goal.hidden.1.weight",
                                     "goal.hidden.1.bias", "goal.output.weight", "goal.output.bias"}


def test_accuracy_over_time_bins_by_normalised_time() -> None:
    times = np.array([0.0, 0.05, 0.5, 0.95, 0.99])
    acc = accuracy_over_time(np.array([1, 0, 2, 2, 1]), np.array([1, 1, 2, 2, 2]), times, bins=10)
    assert acc[0] == 0.5 and acc[5] == 1.0 and acc[9] == 0.5 and acc[1] is None


def test_recorded_particle_episodes_are_goal_labelled() -> None:
    env = make("particle", n_agents=2, max_steps=6)
    spec = parse_spec(paper_spec("task", (4, 10, 10), action_count=5, conv=False, hidden=(8,)))
    policy = FastNetwork.from_module(spec, init_network(spec, 0))
    data = record_episodes(env, dict.fromkeys(env.goals, policy), episodes=3, seed=4)
    assert data.observations.shape == (3 * 2 * 6, 3 * 4 * 10 * 10)
    assert set(np.unique(data.episodes)) == {0, 1, 2}
    assert data.times.min() == 0.0 and data.times.max() == pytest.approx(5 / 6)
    _, infos = env.reset(seed=4)  # the first episode again: the goals it drew
    first = data.goals[data.episodes == 0]
    expected = [env.goals.index(infos[a]["goal"]) for a in ("agent_0", "agent_1") for _ in range(6)]
    assert list(first) == expected


def test_gi_recordings_draw_only_goals_that_have_a_task_policy() -> None:
    import numpy as np
    import pytest

    from trainer import envs
    from trainer.views import goal_sampler

    env = envs.make("cooking", n_agents=2)
    draw = goal_sampler({}, among={"tomato_lettuce", "cucumber_onion", "bread_carrot"})(env)
    rng = np.random.default_rng(0)
    drawn = [draw(rng)["goals"] for _ in range(200)]
    assert {g[0] for g in drawn} == {"tomato_lettuce", "cucumber_onion"}  # the left room's two
    assert {g[1] for g in drawn} == {"bread_carrot"}  # the right room's only one
    with pytest.raises(ValueError, match="agent_1 can pursue none"):
        goal_sampler({}, among={"tomato_lettuce"})(env)
