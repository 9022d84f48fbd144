"""Tests of the cogrid_rescue wrapper: PettingZoo's API, the three views, seeding and the rewards."""

from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from coexist_cogrid import ENV_NAME
from coexist_cogrid.env import (
    ACTIONS,
    FLOOR_CELLS,
    FLOOR_W,
    GOALS,
    LAYERS,
    MAX_AGENTS,
    VIEW_SIZE,
    RescueEnv,
    env,
)
from pettingzoo.test import parallel_api_test, parallel_seed_test

from trainer.envs.base import GI_HISTORY

STAY, UP, DOWN, LEFT, RIGHT, PICK, TOGGLE = range(len(ACTIONS))
RIGHT_DIR, DOWN_DIR, LEFT_DIR, UP_DIR = range(4)  # cogrid's facing directions


def _random_episode(e: RescueEnv, seed: int, steps: int = 30):
    """(step, env) after reset and after each of ``steps`` seeded random joint actions."""
    rng = np.random.default_rng(seed)
    yield 0, e
    for t in range(1, steps + 1):
        if not e.agents:
            return
        e.step({a: int(rng.integers(len(ACTIONS))) for a in e.agents})
        yield t, e


def _layer(view: np.ndarray, name: str) -> np.ndarray:
    k = LAYERS.index(name)
    return view[k * FLOOR_CELLS : (k + 1) * FLOOR_CELLS]


def _cell(row: int, col: int) -> int:
    return (row - 1) * FLOOR_W + (col - 1)


# ------------------------------------------------------------------------------- PettingZoo API


@pytest.mark.parametrize("n_agents", [1, 2, 3, MAX_AGENTS])
def test_parallel_api_test_passes(n_agents: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports contract slips as warnings
        parallel_api_test(env(n_agents=n_agents), num_cycles=60)


def test_parallel_seed_test_passes() -> None:
    parallel_seed_test(lambda: env(n_agents=3), num_cycles=40)


def test_spec_name_is_the_entry_point_name() -> None:
    pyproject = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())
    entry_points = pyproject["project"]["entry-points"]["coexist.environments"]
    assert entry_points == {ENV_NAME: "coexist_cogrid.env:env"}
    spec = env().spec()
    assert spec.name == ENV_NAME
    assert spec.goals == GOALS == env().goals
    assert spec.action_count == len(ACTIONS) == env().action_space("agent_0").n
    assert spec.max_agents == MAX_AGENTS


def test_options_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown cogrid_rescue option"):
        env(no_such_option=1)
    with pytest.raises(ValueError, match="n_agents"):
        env(n_agents=MAX_AGENTS + 1)
    with pytest.raises(ValueError, match="unknown cogrid_rescue goal"):
        env(n_agents=1).reset(seed=0, options={"goals": ["red_victim"]})
    with pytest.raises(ValueError, match="one goal per agent"):
        env(n_agents=2).reset(seed=0, options={"goals": ["green_victim"]})
    e = env(n_agents=2)
    e.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        e.step({"agent_0": len(ACTIONS), "agent_1": 0})
    with pytest.raises(ValueError, match="missing"):
        e.step({"agent_0": 0})


# ------------------------------------------------------------------------------- the views


def test_views_have_the_declared_shapes_and_dtype() -> None:
    e = env(n_agents=3)
    shapes = e.spec().observation_shapes
    assert shapes == {"task": (VIEW_SIZE,), "interaction": (VIEW_SIZE,),
                      "goal_inference": (GI_HISTORY, VIEW_SIZE)}
    e.reset(seed=1)
    for t, _ in _random_episode(e, seed=1):
        for a in e.possible_agents:
            task = e.task_observation(a)
            gi = e.goal_inference_observation(a)
            assert task.shape == shapes["task"] and task.dtype == np.float32
            assert gi.shape == shapes["goal_inference"] and gi.dtype == np.float32
            assert e.observation_space(a).contains(task), (t, a)
            for b in e.possible_agents:
                if b != a:
                    inter = e.interaction_observation(a, b)
                    assert inter.shape == shapes["interaction"] and inter.dtype == np.float32
    # what reset and step return is the task view
    obs, _ = e.reset(seed=2)
    for a, o in obs.items():
        np.testing.assert_array_equal(o, e.task_observation(a))
        assert o.dtype == np.float32


def test_task_view_shows_the_world() -> None:
    e = env(n_agents=2)
    e.reset(seed=0)
    views = e.place_agents([(3, 3), (2, 4)], [UP_DIR, LEFT_DIR])
    v = views["agent_0"]
    assert _layer(v, "own_position")[_cell(3, 3)] == 1 and _layer(v, "own_position").sum() == 1
    assert _layer(v, "others_positions")[_cell(2, 4)] == 1 and _layer(v, "others_positions").sum() == 1
    assert _layer(v, "medkit")[_cell(1, 5)] == 1
    assert _layer(v, "rubble")[[_cell(4, 1), _cell(5, 2)]].tolist() == [1, 1]
    assert _layer(v, "green_victim")[_cell(1, 1)] == 1
    assert _layer(v, "yellow_victim")[_cell(5, 5)] == 1
    assert _layer(v, "purple_victim")[_cell(5, 1)] == 1
    scalars = v[len(LAYERS) * FLOOR_CELLS :]
    assert scalars.tolist() == [0, 0, 0, 1, 0, 0]  # facing up, no medkit anywhere in hand


def test_reset_with_the_same_seed_gives_the_same_observations() -> None:
    def run(seed: int) -> list[dict[str, np.ndarray]]:
        e = env(n_agents=3)
        obs, _ = e.reset(seed=seed)
        frames = [obs]
        rng = np.random.default_rng(99)
        while e.agents and len(frames) < 40:
            obs, *_ = e.step({a: int(rng.integers(len(ACTIONS))) for a in e.agents})
            frames.append(obs)
        return frames

    first, second = run(5), run(5)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        assert a.keys() == b.keys()
        for agent in a:
            np.testing.assert_array_equal(a[agent], b[agent])
    other = run(6)
    assert any(not np.array_equal(first[0][a], other[0][a]) for a in first[0])
    # the same seed places the agents the same way whatever the goals
    e = env(n_agents=2)
    e.reset(seed=3, options={"goals": ["green_victim", "green_victim"]})
    where = e.positions()
    e.reset(seed=3, options={"goals": ["purple_victim", "yellow_victim"]})
    assert e.positions() == where
    # an unseeded reset continues the generator rather than repeating the episode
    e.reset(seed=3)
    start = e.task_observation("agent_0")
    starts = []
    for _ in range(5):
        e.reset()
        starts.append(e.task_observation("agent_0"))
    assert any(not np.array_equal(start, s) for s in starts)


def test_goal_inference_history_is_oldest_first() -> None:
    e = env(n_agents=2)
    e.reset(seed=4)
    seen = {a: [e.task_observation(a)] * GI_HISTORY for a in e.possible_agents}
    for a in e.possible_agents:  # at the start the first view fills the history
        np.testing.assert_array_equal(e.goal_inference_observation(a), np.stack(seen[a]))
    moves = [RIGHT, DOWN, LEFT, UP, RIGHT, DOWN, STAY]
    for t, move in enumerate(moves):
        if not e.agents:
            break
        e.step({a: move for a in e.agents})
        for a in e.possible_agents:
            seen[a] = [*seen[a][1:], e.task_observation(a)]
            gi = e.goal_inference_observation(a)
            np.testing.assert_array_equal(gi, np.stack(seen[a]), err_msg=f"step {t}")
            np.testing.assert_array_equal(gi[-1], e.task_observation(a))  # newest last


def test_goal_inference_history_follows_a_walk() -> None:
    e = env(n_agents=1)
    e.reset(seed=0)
    e.place_agents([(3, 3)], [UP_DIR])
    for move in (RIGHT, RIGHT):  # (3,3) → (3,4) → (3,5)
        e.step({"agent_0": move})
    gi = e.goal_inference_observation("agent_0")
    cells = [int(np.argmax(_layer(v, "own_position"))) for v in gi]
    assert cells == [_cell(3, 3), _cell(3, 4), _cell(3, 5)]


def test_interaction_view_changes_with_the_paired_agent() -> None:
    e = env(n_agents=3)
    e.reset(seed=0)
    e.place_agents([(3, 3), (2, 2), (4, 4)])
    with_1 = e.interaction_observation("agent_0", "agent_1")
    with_2 = e.interaction_observation("agent_0", "agent_2")
    assert not np.array_equal(with_1, with_2)
    assert _layer(with_1, "others_positions").tolist() == np.eye(FLOOR_CELLS)[_cell(2, 2)].tolist()
    assert _layer(with_2, "others_positions").tolist() == np.eye(FLOOR_CELLS)[_cell(4, 4)].tolist()
    # the focal part is the focal agent's own task view; the pairing is not symmetric
    task = e.task_observation("agent_0")
    np.testing.assert_array_equal(_layer(with_1, "own_position"), _layer(task, "own_position"))
    assert not np.array_equal(with_1, e.interaction_observation("agent_1", "agent_0"))
    with pytest.raises(ValueError, match="two different agents"):
        e.interaction_observation("agent_0", "agent_0")
    # who holds the medkit is per pairing too
    e.place_agents([(3, 3), (2, 5), (4, 4)], [UP_DIR, UP_DIR, UP_DIR])
    e.step({"agent_0": STAY, "agent_1": PICK, "agent_2": STAY})
    assert e.interaction_observation("agent_0", "agent_1")[-1] == 1.0
    assert e.interaction_observation("agent_0", "agent_2")[-1] == 0.0
    assert e.task_observation("agent_0")[-1] == 1.0  # "another agent holds it"


# ------------------------------------------------------------------------------- rewards and goals


def test_rewards_follow_each_agents_goal() -> None:
    e = env(n_agents=3, step_penalty=0.01, rescue_reward=1.0)
    e.reset(seed=0, options={"goals": ["green_victim", "yellow_victim", "green_victim"]})
    e.place_agents([(1, 2), (3, 3), (3, 5)], [LEFT_DIR, UP_DIR, UP_DIR])  # agent_0 faces the green victim
    _, rewards, terms, truncs, infos = e.step({"agent_0": TOGGLE, "agent_1": STAY, "agent_2": STAY})
    assert rewards == pytest.approx({"agent_0": 0.99, "agent_1": -0.01, "agent_2": 0.99})
    assert terms == {"agent_0": True, "agent_1": False, "agent_2": True}
    assert not any(truncs.values())
    assert infos["agent_2"]["completed"] and infos["agent_2"]["rescued_by"] == "agent_0"
    assert infos["agent_1"]["rescued_now"] == ["green_victim"] and not infos["agent_1"]["completed"]
    assert e.agents == ["agent_1"]  # the green seekers are done and leave the floor
    assert e.rescued()["green_victim"] and e.positions()["agent_0"] is None
    assert _layer(e.task_observation("agent_1"), "green_victim").sum() == 0


def test_toggle_facing_nothing_is_no_reward() -> None:
    e = env(n_agents=2)
    e.reset(seed=0, options={"goals": ["green_victim", "purple_victim"]})
    e.place_agents([(3, 3), (2, 3)], [DOWN_DIR, DOWN_DIR])
    _, rewards, terms, *_ = e.step({"agent_0": TOGGLE, "agent_1": STAY})
    assert rewards == pytest.approx({"agent_0": -0.01, "agent_1": -0.01})
    assert not any(terms.values())


def test_yellow_victim_needs_the_medkit() -> None:
    e = env(n_agents=1, subgoal_reward=0.25)
    e.reset(seed=0, options={"goals": ["yellow_victim"]})
    e.place_agents([(4, 5)], [DOWN_DIR])  # facing the yellow victim, empty-handed
    _, r, term, *_ = e.step({"agent_0": TOGGLE})
    assert r["agent_0"] == pytest.approx(-0.01) and not term["agent_0"]
    e.place_agents([(2, 5)], [UP_DIR])  # facing the medkit
    _, r, _, _, info = e.step({"agent_0": PICK})
    assert r["agent_0"] == pytest.approx(0.24) and info["agent_0"]["holds_medkit"]  # the sub-goal
    assert e.task_observation("agent_0")[-2] == 1.0
    _, r, *_ = e.step({"agent_0": PICK})  # drop it back up there ...
    _, r, *_ = e.step({"agent_0": PICK})  # ... and take it again: the sub-goal pays once
    assert r["agent_0"] == pytest.approx(-0.01)
    e.step({"agent_0": DOWN})  # (3, 5)
    e.step({"agent_0": DOWN})  # (4, 5)
    _, r, term, _, info = e.step({"agent_0": DOWN})  # blocked by the victim: now facing it
    assert not term["agent_0"]
    _, r, term, _, info = e.step({"agent_0": TOGGLE})
    assert r["agent_0"] == pytest.approx(0.99) and term["agent_0"] and info["agent_0"]["completed"]
    assert e.agents == []


def test_clearing_rubble_helps_the_purple_seeker() -> None:
    e = env(n_agents=2, subgoal_reward=0.25)
    e.reset(seed=0, options={"goals": ["green_victim", "purple_victim"]})
    e.place_agents([(4, 2), (2, 4)], [LEFT_DIR, UP_DIR])  # agent_0 faces the rubble at (4, 1)
    _, r, *_ = e.step({"agent_0": TOGGLE, "agent_1": STAY})
    assert r == pytest.approx({"agent_0": -0.01, "agent_1": 0.24})  # agent_1's sub-goal, by agent_0
    assert _layer(e.task_observation("agent_1"), "rubble")[_cell(4, 1)] == 0
    # the helper can also rescue the purple victim itself: (4, 2) → (4, 1), face down, toggle
    e.step({"agent_0": LEFT, "agent_1": STAY})
    e.step({"agent_0": DOWN, "agent_1": STAY})
    _, r, term, _, info = e.step({"agent_0": TOGGLE, "agent_1": STAY})
    assert r == pytest.approx({"agent_0": -0.01, "agent_1": 0.99})
    assert term == {"agent_0": False, "agent_1": True}
    assert info["agent_1"]["rescued_by"] == "agent_0"


def test_a_finished_agent_leaves_what_it_holds() -> None:
    e = env(n_agents=2)
    e.reset(seed=0, options={"goals": ["yellow_victim", "green_victim"]})
    e.place_agents([(2, 5), (1, 2)], [UP_DIR, LEFT_DIR])
    e.step({"agent_0": PICK, "agent_1": STAY})  # agent_0 takes the medkit
    e.place_agents([(3, 3), (1, 2)], [UP_DIR, LEFT_DIR])
    e.step({"agent_0": TOGGLE, "agent_1": TOGGLE})  # agent_1 rescues green and leaves
    assert e.agents == ["agent_0"]
    e.place_agents([(2, 2), (1, 2)], [UP_DIR, UP_DIR])
    e.step({"agent_0": PICK})  # agent_0 drops the medkit at (1, 2), then ...
    view = e.task_observation("agent_0")
    assert _layer(view, "medkit")[_cell(1, 2)] == 1 and _layer(view, "others_positions").sum() == 0
    e2 = env(n_agents=2)
    e2.reset(seed=0, options={"goals": ["green_victim", "yellow_victim"]})
    e2.place_agents([(2, 5), (3, 3)], [UP_DIR, UP_DIR])
    e2.step({"agent_0": PICK, "agent_1": STAY})
    e2.place_agents([(1, 2), (3, 3)], [LEFT_DIR, UP_DIR])
    e2.step({"agent_0": TOGGLE, "agent_1": STAY})  # agent_0, holding the medkit, finishes at (1, 2)
    view = e2.task_observation("agent_1")  # taken before it left: there it stands, medkit in hand
    assert _layer(view, "others_positions")[_cell(1, 2)] == 1 and view[-1] == 1.0
    e2.step({"agent_1": STAY})
    view = e2.task_observation("agent_1")
    assert _layer(view, "others_positions").sum() == 0  # gone from the floor
    assert _layer(view, "medkit")[_cell(1, 2)] == 1  # left where it stood
    assert view[-1] == 0.0  # nobody holds it any more


def test_stay_is_neutral_and_episodes_truncate() -> None:
    e = env(n_agents=2, max_steps=5)
    obs, _ = e.reset(seed=8)
    for t in range(5):
        new, _, terms, truncs, _ = e.step({a: STAY for a in e.agents})
        for a in new:
            np.testing.assert_array_equal(new[a], obs[a])
        assert all(truncs.values()) == (t == 4) and not any(terms.values())
    assert e.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        e.step({"agent_0": STAY, "agent_1": STAY})


def test_goals_are_drawn_when_not_given() -> None:
    e = env(n_agents=MAX_AGENTS)
    drawn = set()
    for seed in range(20):
        e.reset(seed=seed)
        drawn |= {e.agent_goal(a) for a in e.possible_agents}
    assert drawn == set(GOALS)
    fixed = env(n_agents=2, goals=["purple_victim", "green_victim"])
    _, infos = fixed.reset(seed=0)
    assert [infos[a]["goal"] for a in fixed.possible_agents] == ["purple_victim", "green_victim"]


def test_renders_text_and_rgb() -> None:
    e = env(n_agents=2, render_mode="ansi")
    e.reset(seed=0)
    text = e.render()
    assert isinstance(text, str) and "G" in text and "0" in text
    e = env(n_agents=2, render_mode="rgb_array", cell_pixels=8)
    e.reset(seed=0)
    frame = e.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (56, 56, 3) and frame.dtype == np.uint8
