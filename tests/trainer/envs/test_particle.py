"""The particle env: areas, rewards and dynamics by hand, views, seeding, errors, API tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from trainer import envs
from trainer.envs import particle
from trainer.envs.particle import AREA_HI, AREA_LO, GOALS, PREFERRED_HI, PREFERRED_LO

STAY, RIGHT, DOWN, LEFT, UP = range(5)


def started(**options: object) -> particle.ParticleEnv:
    env = envs.make("particle", **options)
    env.reset(seed=0)
    return env


def step_all(env: particle.ParticleEnv, *actions: int):
    return env.step(dict(zip(env.agents, actions, strict=True)))


# ------------------------------------------------------------------------------- goal areas


def test_goals_are_35_in_the_documented_order() -> None:
    assert len(GOALS) == 35
    assert GOALS[:6] == ("a0", "a1", "a2", "a3", "a4", "b0")
    assert GOALS[24] == "e4"
    assert GOALS[25:30] == ("a", "b", "c", "d", "e")
    assert GOALS[30:] == ("0", "1", "2", "3", "4")
    assert particle.goal_index("c") == 27


@pytest.mark.parametrize(
    ("goal", "lo", "hi", "pref_lo", "pref_hi"),
    [
        ("b3", (0.2, 0.6), (0.4, 0.8), (0.25, 0.65), (0.35, 0.75)),
        ("c", (0.4, 0.0), (0.6, 1.0), (0.45, 0.25), (0.55, 0.75)),
        ("4", (0.0, 0.8), (1.0, 1.0), (0.25, 0.85), (0.75, 0.95)),
    ],
)
def test_area_and_preferred_area_bounds(goal, lo, hi, pref_lo, pref_hi) -> None:
    g = GOALS.index(goal)
    np.testing.assert_allclose(AREA_LO[g], lo)
    np.testing.assert_allclose(AREA_HI[g], hi)
    np.testing.assert_allclose(PREFERRED_LO[g], pref_lo)
    np.testing.assert_allclose(PREFERRED_HI[g], pref_hi)


def test_rectangle_distance_outside_edge_corner_and_inside() -> None:
    lo, hi = np.array([0.2, 0.6]), np.array([0.4, 0.8])
    points = np.array([[0.5, 0.7], [0.5, 0.1], [0.3, 0.7], [0.4, 0.6]])
    np.testing.assert_allclose(
        particle.rectangle_distance(points, lo, hi), [0.1, math.sqrt(0.1**2 + 0.5**2), 0.0, 0.0]
    )


# ------------------------------------------------------------------------------- rewards


def test_reward_is_own_distance_plus_others_distance_to_preferred_area() -> None:
    env = started(goals=["b3", "c"])
    env.set_state([[0.5, 0.1], [0.5, 0.9]])
    _, rewards, _, _, infos = step_all(env, STAY, STAY)
    # agent_0 (b3): own distance from (0.5, 0.1) to [0.2,0.4]x[0.6,0.8] is sqrt(0.1² + 0.5²);
    # agent_1 at (0.5, 0.9) to b3's preferred area [0.25,0.35]x[0.65,0.75]: sqrt(0.15² + 0.15²).
    own_0, others_0 = math.sqrt(0.26), math.sqrt(2 * 0.15**2)
    assert rewards["agent_0"] == pytest.approx(-own_0 - others_0)
    assert infos["agent_0"]["distance"] == pytest.approx(own_0)
    assert infos["agent_0"]["others_distance"] == pytest.approx(others_0)
    # agent_1 (column c) stands inside its area; agent_0 is 0.15 above c's preferred area.
    assert rewards["agent_1"] == pytest.approx(-0.15)
    assert infos["agent_1"]["in_area"] is True
    assert infos["agent_0"]["in_area"] is False


def test_preferred_area_weight_scales_the_others_term() -> None:
    env = started(goals=["b3", "c"], preferred_area_weight=0.5)
    env.set_state([[0.5, 0.1], [0.5, 0.9]])
    _, rewards, _, _, _ = step_all(env, STAY, STAY)
    assert rewards["agent_0"] == pytest.approx(-math.sqrt(0.26) - 0.5 * math.sqrt(2 * 0.15**2))
    assert rewards["agent_1"] == pytest.approx(-0.5 * 0.15)


def test_reward_with_three_agents_sums_every_other_agent() -> None:
    env = started(n_agents=3, goals=["a0", "e4", "e4"])
    # a0's preferred area is [0.05,0.15]²; agent_1 and agent_2 sit 0.1 and 0.2 right of it.
    env.set_state([[0.1, 0.1], [0.25, 0.1], [0.35, 0.1]])
    _, rewards, _, _, _ = step_all(env, STAY, STAY, STAY)
    assert rewards["agent_0"] == pytest.approx(-(0.1 + 0.2))


def test_alone_the_reward_is_only_the_own_distance() -> None:
    env = started(n_agents=1, goals=["e"])
    env.set_state([[0.5, 0.5]])
    _, rewards, _, _, _ = step_all(env, STAY)
    assert rewards["agent_0"] == pytest.approx(-0.3)


# ------------------------------------------------------------------------------- dynamics


def test_one_step_of_damped_point_mass_dynamics_by_hand() -> None:
    env = started(goals=["a0", "a0"])  # accel 2.5, damping 0.25, dt 0.1
    env.set_state([[0.5, 0.5], [0.3, 0.3]], velocities=[[0.2, 0.0], [0.0, 0.0]])
    step_all(env, RIGHT, UP)
    # v' = 0.75 v + 2.5·0.1·direction; p' = p + 0.1 v'.
    np.testing.assert_allclose(env.velocities, [[0.4, 0.0], [0.0, -0.25]])
    np.testing.assert_allclose(env.positions, [[0.54, 0.5], [0.3, 0.275]])
    step_all(env, STAY, DOWN)
    np.testing.assert_allclose(env.velocities, [[0.3, 0.0], [0.0, 0.0625]])
    np.testing.assert_allclose(env.positions, [[0.57, 0.5], [0.3, 0.28125]])


def test_walls_stop_agents_and_drop_velocity_into_the_wall() -> None:
    env = started(goals=["a0", "a0"])
    env.set_state([[0.99, 0.5], [0.5, 0.01]], velocities=[[0.5, 0.1], [0.0, -0.3]])
    step_all(env, RIGHT, LEFT)
    np.testing.assert_allclose(env.positions, [[1.0, 0.5 + 0.1 * 0.075], [0.475, 0.0]])
    np.testing.assert_allclose(env.velocities, [[0.0, 0.075], [-0.25, 0.0]])


def test_max_speed_caps_the_speed() -> None:
    env = started(goals=["a0", "a0"], max_speed=0.3)
    env.set_state([[0.5, 0.5], [0.5, 0.5]], velocities=[[0.4, 0.0], [0.0, 0.0]])
    step_all(env, RIGHT, STAY)
    np.testing.assert_allclose(env.velocities[0], [0.3, 0.0])


# ------------------------------------------------------------------------------- views


def test_spec_declares_the_three_view_shapes() -> None:
    spec = envs.make("particle", n_agents=3).spec()
    assert spec.observation_shapes == {
        "task": (4, 10, 10),
        "interaction": (4, 10, 10),
        "goal_inference": (3, 4, 10, 10),
    }
    assert spec.action_count == 5 and spec.goals == GOALS and spec.max_agents == 5
    assert spec.options["n_agents"] == 3 and spec.options["max_steps"] == 50
    assert envs.make("particle", grid_size=6).spec().observation_shapes["task"] == (4, 6, 6)


def test_task_view_splats_positions_and_look_ahead_velocity() -> None:
    env = started(goals=["a0", "a0"])
    # agent_0 on a cell centre (col 5, row 2) moving right at 0.5/s: 0.2 s ahead is (0.65, 0.25),
    # the centre of col 6; agent_1 half-way between the centres of cols 1 and 2 in row 7.
    obs = env.set_state([[0.55, 0.25], [0.2, 0.75]], velocities=[[0.5, 0.0], [0.0, 0.0]])
    own = obs["agent_0"]
    assert own.shape == (4, 10, 10) and own.dtype == np.float32
    assert own[0, 2, 5] == pytest.approx(1.0) and own[0].sum() == pytest.approx(1.0)
    assert own[1, 2, 6] == pytest.approx(1.0)
    assert own[2, 7, 1] == pytest.approx(0.5) and own[2, 7, 2] == pytest.approx(0.5)
    np.testing.assert_allclose(own[3], own[2])  # agent_1 stands still
    np.testing.assert_array_equal(obs["agent_1"][0], own[2])
    np.testing.assert_array_equal(obs["agent_1"][2], own[0])
    np.testing.assert_array_equal(env.task_observation("agent_0"), own)
    assert env.observation_space("agent_0").contains(own)


def test_positions_on_the_walls_go_to_the_border_cells() -> None:
    env = started(goals=["a0", "a0"])
    obs = env.set_state([[0.0, 1.0], [1.0, 0.0]])
    assert obs["agent_0"][0, 9, 0] == pytest.approx(1.0)
    assert obs["agent_0"][2, 0, 9] == pytest.approx(1.0)


def test_interaction_view_keeps_only_the_given_other() -> None:
    env = started(n_agents=3, goals=["a0", "b1", "c2"])
    obs = env.set_state([[0.15, 0.15], [0.55, 0.55], [0.85, 0.35]])
    view = env.interaction_observation("agent_0", "agent_2")
    assert view.shape == (4, 10, 10)
    np.testing.assert_array_equal(view[:2], obs["agent_0"][:2])
    np.testing.assert_array_equal(view[2:], obs["agent_2"][:2])
    assert view[2].sum() == pytest.approx(1.0) and obs["agent_0"][2].sum() == pytest.approx(2.0)


def test_with_two_agents_the_interaction_view_is_the_task_view() -> None:
    env = started()
    step_all(env, RIGHT, DOWN)
    np.testing.assert_array_equal(
        env.interaction_observation("agent_1", "agent_0"), env.task_observation("agent_1")
    )


def test_goal_inference_view_stacks_the_last_three_task_views_oldest_first() -> None:
    env = envs.make("particle")
    first, _ = env.reset(seed=3)
    gi = env.goal_inference_observation("agent_1")
    assert gi.shape == (3, 4, 10, 10)
    for k in range(3):
        np.testing.assert_array_equal(gi[k], first["agent_1"])
    seen = [first["agent_1"]]
    for actions in ((RIGHT, RIGHT), (DOWN, UP), (LEFT, STAY)):
        obs, *_ = step_all(env, *actions)
        seen.append(obs["agent_1"])
    np.testing.assert_array_equal(env.goal_inference_observation("agent_1"), np.stack(seen[-3:]))


# ------------------------------------------------------------------------------- episode, info


def test_info_keys_and_completion_only_at_the_last_step() -> None:
    env = envs.make("particle", goals=["c2", "c"], max_steps=3)
    _, infos = env.reset(seed=0)
    assert set(infos["agent_0"]) == {
        "goal",
        "goal_index",
        "distance",
        "others_distance",
        "in_area",
        "reached",
        "completed",
    }
    assert infos["agent_0"]["goal"] == "c2" and infos["agent_1"]["goal_index"] == 27
    env.set_state([[0.5, 0.5], [0.5, 0.5]])
    for expected_last in (False, False, True):
        _, _, terms, truncs, infos = step_all(env, STAY, STAY)
        assert infos["agent_0"]["in_area"] and infos["agent_0"]["reached"]
        assert infos["agent_0"]["completed"] is expected_last
        assert truncs == {"agent_0": expected_last, "agent_1": expected_last}
        assert terms == {"agent_0": False, "agent_1": False}
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        step_all(env)


def test_goals_from_reset_options_override_for_one_episode() -> None:
    env = envs.make("particle", goals=["a0", "a1"])
    _, infos = env.reset(seed=0, options={"goals": ["e4", "3"]})
    assert [infos[a]["goal"] for a in env.agents] == ["e4", "3"]
    _, infos = env.reset(seed=0)
    assert [infos[a]["goal"] for a in env.agents] == ["a0", "a1"]


def test_same_seed_same_episode_other_seed_other_episode() -> None:
    def episode(seed: int) -> list[np.ndarray]:
        env = envs.make("particle", n_agents=3)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [np.stack(list(obs.values()))]
        while env.agents:
            obs, rewards, *_ = env.step({a: int(rng.integers(5)) for a in env.agents})
            out.append(np.stack(list(obs.values())))
            out.append(np.array(list(rewards.values())))
        return out

    a, b, c = episode(11), episode(11), episode(12)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_start_positions_do_not_depend_on_the_goals_given() -> None:
    free = envs.make("particle")
    fixed = envs.make("particle", goals=["a0", "b0"])
    free.reset(seed=5)
    fixed.reset(seed=5)
    np.testing.assert_array_equal(free.positions, fixed.positions)


# ------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("action", [5, -1, 1.5, "up", None, True])
def test_invalid_action_names_the_value(action: object) -> None:
    env = started()
    with pytest.raises(ValueError, match=f"invalid action {action!r} for agent_1"):
        env.step({"agent_0": 0, "agent_1": action})


def test_missing_or_extra_actions_are_rejected() -> None:
    env = started()
    with pytest.raises(ValueError, match=r"missing \['agent_1'\]"):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError, match=r"extra \['agent_7'\]"):
        env.step({"agent_0": 0, "agent_1": 0, "agent_7": 0})


def test_numpy_integer_actions_are_accepted() -> None:
    """A numpy integer (or 0-d array) action moves an agent as the same plain int does."""
    env = started(goals=["a0", "a0"])
    env.set_state([[0.5, 0.5], [0.3, 0.3]])
    _, rewards, _, _, _ = env.step({"agent_0": np.int64(RIGHT), "agent_1": np.array(DOWN)})
    # From rest: v' = 2.5·0.1·direction, p' = p + 0.1 v' (as in the by-hand dynamics test).
    np.testing.assert_allclose(env.velocities, [[0.25, 0.0], [0.0, 0.25]])
    np.testing.assert_allclose(env.positions, [[0.525, 0.5], [0.3, 0.325]])
    plain = started(goals=["a0", "a0"])
    plain.set_state([[0.5, 0.5], [0.3, 0.3]])
    _, plain_rewards, _, _, _ = plain.step({"agent_0": RIGHT, "agent_1": DOWN})
    np.testing.assert_array_equal(env.positions, plain.positions)
    assert rewards == plain_rewards


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"goals": ["b3", "f9"]}, "unknown particle goal 'f9'"),
        ({"goals": ["b3"]}, "one goal per agent"),
        ({"goals": "b3"}, "list of goal names"),
        ({"n_agents": 6}, "'n_agents' must be an integer in \\[1, 5\\], got 6"),
        ({"n_agents": 0}, "got 0"),
        ({"grid_size": 1}, "'grid_size'"),
        ({"max_steps": 2.5}, "'max_steps'"),
        ({"damping": 1.5}, "'damping'"),
        ({"dt": 0}, "'dt'"),
        ({"accel": float("nan")}, "'accel'"),
        ({"render_mode": "human"}, "unknown render_mode 'human'"),
        ({"speed": 3}, "unknown particle option\\(s\\) 'speed'"),
    ],
)
def test_bad_options_are_value_errors_naming_the_value(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        envs.make("particle", **options)


def test_bad_goals_at_reset_and_bad_agents_in_views() -> None:
    env = envs.make("particle")
    with pytest.raises(ValueError, match="unknown particle goal 'zz'"):
        env.reset(seed=0, options={"goals": ["a0", "zz"]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent 'agent_9'"):
        env.task_observation("agent_9")
    with pytest.raises(ValueError, match="two different agents"):
        env.interaction_observation("agent_0", "agent_0")


# ------------------------------------------------------------------------------- rendering, API


def test_render_rgb_and_text() -> None:
    env = started(render_mode="rgb_array")
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (320, 320, 3)
    assert frame.dtype == np.uint8 and frame.min() < 255
    text = started(render_mode="ansi", goals=["b3", "c"]).render()
    assert isinstance(text, str) and "goal b3" in text and "agent_1" in text
    with pytest.warns(UserWarning, match="render_mode"):
        assert started().render() is None


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_pettingzoo_conformance(n: int) -> None:
    parallel_api_test(envs.make("particle", n_agents=n), num_cycles=200)
    parallel_seed_test(lambda: envs.make("particle", n_agents=n))
