"""The foraging wrapper: rewards by hand, episode end, views, parity with raw lbforaging, errors."""

from __future__ import annotations

import numpy as np
import pytest
from lbforaging.foraging.environment import ForagingEnv as RawForagingEnv
from pettingzoo.test import parallel_api_test, parallel_seed_test

from trainer import envs
from trainer.envs import foraging

NONE, NORTH, SOUTH, WEST, EAST, LOAD = range(6)


def started(**options: object) -> foraging.ForagingEnv:
    env = envs.make("foraging", **options)
    env.reset(seed=0)
    return env


def field_with(*foods: tuple[int, int, int], size: int = 8) -> np.ndarray:
    grid = np.zeros((size, size), dtype=np.int32)
    for r, c, level in foods:
        grid[r, c] = level
    return grid


def step_all(env: foraging.ForagingEnv, *actions: int):
    return env.step(dict(zip(env.agents, actions, strict=True)))


# ------------------------------------------------------------------------------- rewards


def test_step_penalty_is_added_every_step() -> None:
    env = started()
    env.set_state(field_with((3, 3, 2)), positions=[(0, 0), (7, 7)], levels=[1, 1])
    _, rewards, _, _, infos = step_all(env, NONE, NONE)
    assert rewards == {"agent_0": pytest.approx(-0.0025), "agent_1": pytest.approx(-0.0025)}
    assert infos["agent_0"]["food"] == 0.0
    env = started(step_penalty=0.1)
    env.set_state(field_with((3, 3, 2)), positions=[(0, 0), (7, 7)], levels=[1, 1])
    _, rewards, _, _, _ = step_all(env, EAST, SOUTH)
    assert rewards["agent_0"] == pytest.approx(-0.1)


def test_own_food_is_the_task_reward_and_the_others_food_is_in_info() -> None:
    env = started()
    # Food of level 2 at (3,3) and 3 at (5,6); agent_0 (level 2) stands west of the first.
    env.set_state(field_with((3, 3, 2), (5, 6, 3)), positions=[(3, 2), (0, 7)], levels=[2, 1])
    _, rewards, terms, truncs, infos = step_all(env, LOAD, NONE)
    assert rewards["agent_0"] == pytest.approx(2.0 - 0.0025)
    assert rewards["agent_1"] == pytest.approx(-0.0025)
    assert infos["agent_0"]["food"] == 2.0 and infos["agent_0"]["food_others"] == 0.0
    assert infos["agent_1"]["food"] == 0.0 and infos["agent_1"]["food_others"] == 2.0
    assert infos["agent_1"]["food_others_collected"] == 2.0
    assert infos["agent_0"]["food_remaining"] == 3 and not infos["agent_0"]["completed"]
    assert terms["agent_0"] is False and truncs["agent_0"] is False
    assert env.lbf.field[3, 3] == 0


def test_food_loaded_together_is_shared_by_level() -> None:
    env = started(n_agents=3)
    # Level-3 food at (3,3): agent_0 (level 1) west of it, agent_1 (level 2) east; agent_2 away.
    env.set_state(
        field_with((3, 3, 3), (6, 5, 1)), positions=[(3, 2), (3, 4), (0, 0)], levels=[1, 2, 2]
    )
    _, rewards, _, _, infos = step_all(env, LOAD, LOAD, NONE)
    assert infos["agent_0"]["food"] == pytest.approx(1.0)
    assert infos["agent_1"]["food"] == pytest.approx(2.0)
    assert infos["agent_0"]["food_others"] == pytest.approx(2.0)
    assert infos["agent_2"]["food_others"] == pytest.approx(3.0)
    assert rewards["agent_1"] == pytest.approx(2.0 - 0.0025)


def test_a_single_low_level_agent_cannot_load_heavy_food() -> None:
    env = started(load_penalty=0.5)
    env.set_state(field_with((3, 3, 3)), positions=[(3, 2), (7, 7)], levels=[2, 2])
    _, rewards, _, _, infos = step_all(env, LOAD, NONE)
    assert infos["agent_0"]["food"] == 0.0
    assert rewards["agent_0"] == pytest.approx(-0.5 - 0.0025)  # lbforaging's failed-load penalty
    assert env.lbf.field[3, 3] == 3


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_team_food_levels_follow_the_three_lowest_agents(n: int) -> None:
    """``food_levels="team"``: every food's level is in 1 … min(3, S − 1), S the three lowest
    agents' summed level, so the team can always load it; across seeds every allowed level
    occurs, and the fixed rule (lbforaging's) leaves food no lone agent can load."""
    env = envs.make("foraging", n_agents=n, food_levels="team")
    seen: dict[int, set[int]] = {}
    for seed in range(200):
        env.reset(seed=seed)
        lbf = env._lbf
        lowest = sorted(int(p.level) for p in lbf.players)[:3]
        top = max(1, min(3, sum(lowest) - 1))
        levels = lbf.field[lbf.field > 0]
        assert len(levels) == 4 and levels.max() <= top
        seen.setdefault(top, set()).update(int(v) for v in levels)
        # The reward's food total is the re-levelled field's: loading undoes lbforaging's share.
        assert env._food_total == int(lbf.field.sum()) == lbf._food_spawned
    assert all(levels == set(range(1, top + 1)) for top, levels in seen.items()), seen
    if n == 1:
        assert seen.keys() == {1}
        fixed = envs.make("foraging", n_agents=1)
        beyond = 0
        for seed in range(200):
            fixed.reset(seed=seed)
            beyond += int(fixed._lbf.field.max() > fixed._lbf.players[0].level)
        assert beyond > 100  # alone, most fixed-rule fields hold food the agent cannot load


def test_team_food_levels_are_seeded_and_change_nothing_else() -> None:
    a, b = envs.make("foraging", food_levels="team"), envs.make("foraging", food_levels="team")
    fixed = envs.make("foraging")
    a.reset(seed=11)
    b.reset(seed=11)
    fixed.reset(seed=11)
    assert np.array_equal(a._lbf.field, b._lbf.field)
    assert np.array_equal(a._lbf.field > 0, fixed._lbf.field > 0)  # lbforaging's positions
    assert [p.position for p in a._lbf.players] == [p.position for p in fixed._lbf.players]
    assert a.spec().options["food_levels"] == "team"
    assert "food_levels" not in fixed.spec().options  # as declared before the option existed


def test_normalize_reward_gives_lbforagings_normalised_share() -> None:
    env = started(normalize_reward=True, step_penalty=0.0)
    env.set_state(field_with((3, 3, 2), (5, 6, 3)), positions=[(3, 2), (0, 7)], levels=[2, 1])
    _, rewards, _, _, infos = step_all(env, LOAD, NONE)
    assert rewards["agent_0"] == pytest.approx(2 * 2 / (2 * 5))  # level·food / (Σ levels · total)
    assert infos["agent_0"]["food"] == 2.0


# ------------------------------------------------------------------------------- episode end


def test_loading_the_last_food_terminates_and_completes() -> None:
    env = started()
    env.set_state(field_with((3, 3, 1)), positions=[(3, 2), (7, 7)], levels=[1, 1])
    _, _, terms, truncs, infos = step_all(env, LOAD, NONE)
    assert terms == {"agent_0": True, "agent_1": True}
    assert truncs == {"agent_0": False, "agent_1": False}
    assert infos["agent_1"]["completed"] is True and infos["agent_0"]["food_collected"] == 1.0
    assert env.agents == []


def test_the_step_limit_truncates_rather_than_terminates() -> None:
    env = started(max_steps=3)
    env.set_state(field_with((3, 3, 1)), positions=[(0, 0), (7, 7)], levels=[1, 1])
    for last in (False, False, True):
        _, _, terms, truncs, infos = step_all(env, NONE, NONE)
        assert truncs["agent_0"] is last and terms["agent_0"] is False
    assert infos["agent_0"]["completed"] is False
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        step_all(env)


# ------------------------------------------------------------------------------- views


def test_spec_declares_the_three_view_shapes() -> None:
    spec = envs.make("foraging", n_agents=4).spec()
    assert spec.observation_shapes == {
        "task": (4, 8, 8),
        "interaction": (4, 8, 8),
        "goal_inference": (3, 4, 8, 8),
    }
    assert spec.action_count == 6 and spec.goals == ("collect_food",) and spec.max_agents == 5
    assert spec.options["max_steps"] == 400 and spec.options["step_penalty"] == 0.0025


def test_task_view_layers_from_the_field_and_players() -> None:
    env = started(n_agents=3)
    obs = env.set_state(
        field_with((3, 3, 3), (5, 6, 1)), positions=[(3, 2), (0, 7), (6, 1)], levels=[1, 2, 2]
    )
    own = obs["agent_0"]
    assert own.shape == (4, 8, 8) and own.dtype == np.float32
    expected_own = np.zeros((8, 8))
    expected_own[3, 2] = 1
    expected_others = np.zeros((8, 8))
    expected_others[0, 7] = expected_others[6, 1] = 2
    np.testing.assert_array_equal(own[0], expected_own)
    np.testing.assert_array_equal(own[1], field_with((3, 3, 3), (5, 6, 1)))
    np.testing.assert_array_equal(own[2], expected_others)
    assert own[3].sum() == 64 - 2 - 3 and own[3, 3, 3] == 0 and own[3, 0, 7] == 0
    assert own[3, 0, 0] == 1
    assert env.observation_space("agent_0").contains(own)
    np.testing.assert_array_equal(env.task_observation("agent_0"), own)


def test_interaction_view_shows_only_the_given_other() -> None:
    env = started(n_agents=3)
    obs = env.set_state(field_with((3, 3, 3)), positions=[(3, 2), (0, 7), (6, 1)], levels=[1, 2, 2])
    view = env.interaction_observation("agent_0", "agent_2")
    np.testing.assert_array_equal(view[:2], obs["agent_0"][:2])
    assert view[2].sum() == 2 and view[2, 6, 1] == 2
    assert view[3, 0, 7] == 1 and view[3, 6, 1] == 0  # agent_1 is not in this view
    two = started()
    two.set_state(field_with((3, 3, 3)), positions=[(3, 2), (0, 7)], levels=[1, 2])
    np.testing.assert_array_equal(
        two.interaction_observation("agent_1", "agent_0"), two.task_observation("agent_1")
    )


def test_goal_inference_view_stacks_the_last_three_task_views_oldest_first() -> None:
    env = envs.make("foraging")
    first, _ = env.reset(seed=4)
    np.testing.assert_array_equal(env.goal_inference_observation("agent_0")[0], first["agent_0"])
    seen = [first["agent_0"]]
    for actions in ((EAST, WEST), (SOUTH, NORTH), (WEST, EAST)):
        obs, *_ = step_all(env, *actions)
        seen.append(obs["agent_0"])
    gi = env.goal_inference_observation("agent_0")
    assert gi.shape == (3, 4, 8, 8)
    np.testing.assert_array_equal(gi, np.stack(seen[-3:]))


# ------------------------------------------------------------------------------- seeding, parity


def random_episode(seed: int, steps: int = 60) -> list[np.ndarray]:
    env = envs.make("foraging", n_agents=3)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(1)
    out = [np.stack(list(obs.values()))]
    for _ in range(steps):
        if not env.agents:
            break
        obs, rewards, *_ = env.step({a: int(rng.integers(6)) for a in env.agents})
        out += [np.stack(list(obs.values())), np.array(list(rewards.values()))]
    return out


def test_same_seed_same_episode_other_seed_other_episode() -> None:
    a, b, c = random_episode(21), random_episode(21), random_episode(22)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_the_game_is_lbforagings_own_step_for_step() -> None:
    raw = RawForagingEnv(
        players=2,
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
    raw.reset(seed=9)
    env = envs.make("foraging", step_penalty=0.0)
    env.reset(seed=9)
    total = int(raw.field.sum())
    rng = np.random.default_rng(3)
    for _ in range(400):
        joint = tuple(int(a) for a in rng.integers(0, 6, size=2))
        _, raw_rewards, done, _, _ = raw.step(joint)
        _, rewards, *_ = env.step(dict(zip(env.agents, joint, strict=True)))
        np.testing.assert_array_equal(env.lbf.field, raw.field)
        assert [p.position for p in env.lbf.players] == [p.position for p in raw.players]
        assert list(rewards.values()) == pytest.approx([r * total for r in raw_rewards])
        if done:
            break
    assert not env.agents


# ------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("action", [6, -1, 2.0, "load", None])
def test_invalid_action_names_the_value(action: object) -> None:
    env = started()
    with pytest.raises(ValueError, match=f"invalid action {action!r} for agent_0"):
        env.step({"agent_0": action, "agent_1": 0})


def test_missing_actions_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"missing \['agent_1'\]"):
        started().step({"agent_0": 0})


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"goals": ["collect_food", "eat_apples"]}, "unknown foraging goal 'eat_apples'"),
        ({"goals": ["collect_food"]}, "one goal per agent"),
        ({"n_agents": 6}, "'n_agents' must be an integer in \\[1, 5\\], got 6"),
        ({"field_size": 4}, "'field_size'"),
        ({"max_food_level": 0}, "'max_food_level'"),
        ({"min_player_level": 3}, "'max_player_level'"),
        ({"step_penalty": -1}, "'step_penalty'"),
        ({"food_levels": "paper"}, "'food_levels' must be one of fixed, team, got 'paper'"),
        ({"normalize_reward": "yes"}, "'normalize_reward' must be true or false"),
        ({"render_mode": "human"}, "unknown render_mode 'human'"),
        ({"grid_observation": True}, "unknown foraging option\\(s\\) 'grid_observation'"),
    ],
)
def test_bad_options_are_value_errors_naming_the_value(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        envs.make("foraging", **options)


def test_bad_goals_at_reset_and_bad_agents_in_views() -> None:
    env = envs.make("foraging")
    with pytest.raises(ValueError, match="unknown foraging goal 'x'"):
        env.reset(seed=0, options={"goals": ["collect_food", "x"]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent 'agent_3'"):
        env.goal_inference_observation("agent_3")
    with pytest.raises(ValueError, match="two different agents"):
        env.interaction_observation("agent_1", "agent_1")


# ------------------------------------------------------------------------------- rendering, API


def test_render_rgb_and_text() -> None:
    env = started(render_mode="rgb_array")
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (320, 320, 3)
    assert frame.dtype == np.uint8
    env = started(render_mode="ansi")
    env.set_state(field_with((3, 3, 2)), positions=[(3, 2), (0, 7)], levels=[1, 2])
    lines = env.render().splitlines()  # type: ignore[union-attr]
    assert lines[0].startswith("step 0/400") and lines[5] == " 3  .  . A1 *2  .  .  .  ."
    assert lines[2].endswith("B2")


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_pettingzoo_conformance(n: int) -> None:
    parallel_api_test(envs.make("foraging", n_agents=n), num_cycles=500)
    parallel_seed_test(lambda: envs.make("foraging", n_agents=n))
