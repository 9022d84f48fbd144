"""The split kitchen: map, mechanics, exact rewards, scenarios, views, seeding, errors, API."""

from __future__ import annotations

import json
import warnings
from typing import Any

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from trainer.envs import make
from trainer.envs.cooking import (
    BOARD,
    COUNTER,
    DELIVERY,
    DISPENSER,
    FLOOR,
    GOALS,
    LAYERS,
    LEFT_ONLY,
    LEFT_REACH,
    RECIPES,
    RIGHT_REACH,
    STATION,
    CookingEnv,
)

STAY, LEFT, RIGHT, DOWN, UP = range(5)
TIME = 5.0 / 400  # the default time penalty per step
L = {name: k for k, name in enumerate(LAYERS)}


def cell(x: int, y: int) -> int:
    return x * 7 + y


def kitchen(**options: Any) -> CookingEnv:
    env = make("cooking", **options)
    assert isinstance(env, CookingEnv)
    return env


def start(env: CookingEnv, seed: int = 0, **reset_options: Any) -> tuple[dict, dict]:
    return env.reset(seed=seed, options=reset_options)


def where(env: CookingEnv, agent: str) -> tuple[int, int]:
    return env.layout()["agents"][agent]


# A tomato + lettuce salad cooked end to end by the left agent from (1, 2), lettuce at (0, 2),
# tomato on the shared counter at (3, 2); the step numbers and rewards are worked out by hand.
SALAD_ITEMS = [("lettuce", (0, 2)), ("tomato", (3, 2))]
SALAD_SCRIPT = [
    LEFT,   # 1  pick up the lettuce from (0, 2)
    UP,     # 2  to (1, 1)
    LEFT,   # 3  lettuce onto the board at (0, 1)
    LEFT,   # 4  chop it                                  +5 lettuce chopped
    DOWN,   # 5  to (1, 2)
    DOWN,   # 6  to (1, 3)
    LEFT,   # 7  a plate from the dispenser at (0, 3)
    UP,     # 8  to (1, 2)
    UP,     # 9  to (1, 1)
    LEFT,   # 10 the chopped lettuce onto the plate       +5 one on a plate
    RIGHT,  # 11 to (2, 1)
    RIGHT,  # 12 put the plate on the counter at (3, 1)
    DOWN,   # 13 to (2, 2)
    RIGHT,  # 14 pick up the tomato from (3, 2)
    DOWN,   # 15 to (2, 3)
    RIGHT,  # 16 tomato onto the shared board at (3, 3)
    RIGHT,  # 17 chop it                                  +5 tomato chopped
    UP,     # 18 to (2, 2)
    UP,     # 19 to (2, 1)
    RIGHT,  # 20 pick up the plate from (3, 1)
    DOWN,   # 21 to (2, 2)
    DOWN,   # 22 to (2, 3)
    RIGHT,  # 23 the chopped tomato onto the plate        +5 both on one plate
    UP,     # 24 to (2, 2)
    UP,     # 25 to (2, 1)
    UP,     # 26 deliver at (2, 0)                        +20
]
SALAD_BONUS = {4: 5.0, 10: 5.0, 17: 5.0, 23: 5.0, 26: 20.0}
SALAD_SUBGOALS = {4: 1, 10: 2, 17: 3, 23: 4, 26: 5}


# ------------------------------------------------------------------------------------ map


def test_map_is_the_drawn_kitchen() -> None:
    stations = {cell(2, 0): DELIVERY, cell(4, 0): DELIVERY, cell(7, 0): DELIVERY,
                cell(4, 6): DELIVERY, cell(7, 6): DELIVERY, cell(0, 1): BOARD,
                cell(3, 3): BOARD, cell(8, 4): BOARD, cell(0, 3): DISPENSER,
                cell(8, 3): DISPENSER}
    floor = {cell(x, y) for x in (1, 2, 4, 5, 6, 7) for y in range(1, 6)}
    for c in range(63):
        expected = stations.get(c, FLOOR if c in floor else COUNTER)
        assert STATION[c] == expected, divmod(c, 7)
    left_only = {cell(1, 0), cell(0, 2), cell(0, 4), cell(0, 5), cell(1, 6), cell(2, 6)}
    assert left_only == LEFT_ONLY
    shared = {cell(3, 1), cell(3, 2), cell(3, 4), cell(3, 5)}
    assert shared == LEFT_REACH & RIGHT_REACH
    assert len(RIGHT_REACH - shared) == 7
    assert GOALS == ("tomato_lettuce", "cucumber_onion", "apple_watermelon", "bread_tomato",
                     "bread_carrot", "bread_banana", "bread_pepper")


def test_static_layers_mark_the_stations() -> None:
    env = kitchen(n_agents=1)
    obs, _ = start(env, positions={"agent_0": (1, 2)}, items=[])
    o = obs["agent_0"]
    assert o.shape == (27, 9, 7) and o.dtype == np.float32
    assert o[L["counter"]].sum() == 63 - 30 - 10  # every non-floor cell but the 10 stations
    boards = o[L["cutting_board"]]
    assert boards[0, 1] == boards[3, 3] == boards[8, 4] == 1 and boards.sum() == 3
    assert o[L["plate_dispenser"]].sum() == 2 and o[L["delivery"]].sum() == 5
    assert o[L["self"]].sum() == 1 and o[L["self"], 1, 2] == 1
    assert o[L["others"]].sum() == 0
    assert o[: L["plate"] + 1].sum() == 0  # no items


# ------------------------------------------------------------------------------ rewards


def test_salad_cooked_end_to_end_with_exact_rewards() -> None:
    env = kitchen(n_agents=1, goals=["tomato_lettuce"])
    _, infos = start(env, positions={"agent_0": (1, 2)}, items=SALAD_ITEMS)
    assert infos["agent_0"] == {"goal": "tomato_lettuce", "subgoals_done": 0,
                                "subgoals_total": 5, "completed": False}
    total = 0.0
    done = 0
    for t, action in enumerate(SALAD_SCRIPT, start=1):
        assert env.agents == ["agent_0"], t
        _, rewards, terms, truncs, infos = env.step({"agent_0": action})
        assert rewards["agent_0"] == pytest.approx(SALAD_BONUS.get(t, 0.0) - TIME), t
        done = SALAD_SUBGOALS.get(t, done)
        assert infos["agent_0"]["subgoals_done"] == done, t
        assert terms["agent_0"] is (t == 26) and truncs["agent_0"] is False
        total += rewards["agent_0"]
    assert infos["agent_0"]["completed"] is True
    assert total == pytest.approx(40.0 - 26 * TIME)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_reward_numbers_are_options_and_step_limit_truncates() -> None:
    env = kitchen(n_agents=1, goals=["tomato_lettuce"], node_reward=2.0, node_penalty=3.0,
                  delivery_reward=7.0, time_penalty=1.0, max_steps=30)
    start(env, positions={"agent_0": (1, 2)}, items=SALAD_ITEMS)
    rewards = [env.step({"agent_0": a})[1]["agent_0"] for a in SALAD_SCRIPT]
    expected = [{4: 2.0, 10: 2.0, 17: 2.0, 23: 2.0, 26: 7.0}.get(t, 0.0) - 1.0 / 30
                for t in range(1, 27)]
    assert rewards == pytest.approx(expected)

    env = kitchen(n_agents=2, max_steps=3)
    start(env)
    for t in range(1, 4):
        _, _, terms, truncs, _ = env.step({"agent_0": STAY, "agent_1": STAY})
        assert truncs == {"agent_0": t == 3, "agent_1": t == 3}
        assert terms == {"agent_0": False, "agent_1": False}
    assert env.agents == []


def test_a_wrong_ingredient_on_the_plate_loses_a_node() -> None:
    env = kitchen(n_agents=1, goals=["tomato_lettuce"])
    _, infos = start(env, positions={"agent_0": (1, 3)},
                     items=[("chopped_tomato", (0, 2)), ("chopped_onion", (3, 1))])
    assert infos["agent_0"]["subgoals_done"] == 1  # the tomato starts chopped: no reward for it
    steps = [(LEFT, 0.0, 1), (UP, 0.0, 1), (LEFT, 5.0, 2), (UP, 0.0, 2), (RIGHT, 0.0, 2),
             (RIGHT, -5.0, 1)]  # the onion joins the tomato's plate: "one on a plate" is lost
    for action, bonus, done in steps:
        _, rewards, _, _, infos = env.step({"agent_0": action})
        assert rewards["agent_0"] == pytest.approx(bonus - TIME)
        assert infos["agent_0"]["subgoals_done"] == done
    assert env.layout()["holding"]["agent_0"] == "plate[onion,tomato]"


def test_a_second_half_dish_on_its_own_plate_earns_nothing() -> None:
    # Revision 1 paid +5 for the lettuce on a second plate: two half-dishes, which no move can
    # join, were worth as much as one, and most right-room task runs ended there.
    env = kitchen(n_agents=1, goals=["tomato_lettuce"])
    _, infos = start(env, positions={"agent_0": (1, 3)},
                     items=[("plate[tomato]", (3, 4)), ("chopped_lettuce", (0, 2))])
    assert infos["agent_0"]["subgoals_done"] == 3  # both chopped, one on a plate
    for action in (LEFT, UP, LEFT, DOWN, DOWN, RIGHT, RIGHT):  # a new plate, the lettuce onto it,
        _, rewards, _, _, infos = env.step({"agent_0": action})  # then into the tomato's plate
        assert rewards["agent_0"] == pytest.approx(-TIME)
        assert infos["agent_0"]["subgoals_done"] == 3
    assert env.layout()["holding"]["agent_0"] == "plate[lettuce]"  # plates do not merge
    assert ("plate[tomato]", (3, 4)) in env.layout()["items"]


def test_a_plate_holds_two_and_delivery_takes_only_the_own_dish() -> None:
    env = kitchen(n_agents=1, goals=["tomato_lettuce"])
    start(env, positions={"agent_0": (2, 1)},
          items=[("plate[onion,tomato]", (3, 1)), ("chopped_lettuce", (3, 2))])
    env.step({"agent_0": RIGHT})  # pick up the plate
    env.step({"agent_0": DOWN})
    _, rewards, *_ = env.step({"agent_0": RIGHT})  # full plate: the lettuce stays on the counter
    assert rewards["agent_0"] == pytest.approx(-TIME)
    assert ("chopped_lettuce", (3, 2)) in env.layout()["items"]
    env.step({"agent_0": UP})
    _, rewards, terms, *_ = env.step({"agent_0": UP})  # a wrong dish is not accepted
    assert rewards["agent_0"] == pytest.approx(-TIME) and not terms["agent_0"]
    assert env.layout()["holding"]["agent_0"] == "plate[onion,tomato]"


def test_a_finished_agent_leaves_and_the_others_go_on() -> None:
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"])
    start(env, positions={"agent_0": (1, 2), "agent_1": (6, 3)}, items=SALAD_ITEMS)
    for action in SALAD_SCRIPT[:-1]:
        env.step({"agent_0": action, "agent_1": STAY})
    obs, rewards, terms, truncs, _ = env.step({"agent_0": UP, "agent_1": STAY})
    assert terms == {"agent_0": True, "agent_1": False} and truncs["agent_0"] is False
    assert rewards["agent_0"] == pytest.approx(20.0 - TIME)
    assert set(obs) == {"agent_0", "agent_1"}
    assert obs["agent_0"][L["self"], 2, 1] == 1  # its last view still shows where it stood
    assert env.agents == ["agent_1"]
    obs, *_ = env.step({"agent_1": LEFT})
    assert set(obs) == {"agent_1"} and obs["agent_1"][L["others"]].sum() == 0
    with pytest.raises(ValueError, match=r"agent_0.*finished"):
        env.step({"agent_0": STAY, "agent_1": STAY})
    with pytest.raises(ValueError, match="finished"):
        env.task_observation("agent_0")


# ------------------------------------------------------------------ staying after delivery
# stay_after_delivery=True: an agent that delivers stays in the kitchen and keeps acting, paid
# nothing more, until every agent has delivered or the step limit.

SALAD_PLATE = ("plate[lettuce,tomato]", (3, 1))  # agent_0's dish, ready, next to (2, 1)
CARROT_PLATE = ("plate[bread,carrot]", (5, 0))  # a right-room dish, ready, above (5, 1)


def test_stay_after_delivery_is_off_by_default_and_declared_when_on() -> None:
    off, on = kitchen(n_agents=2), kitchen(n_agents=2, stay_after_delivery=True)
    assert off.stay_after_delivery is False and on.stay_after_delivery is True
    assert "stay_after_delivery" not in off.spec().options  # stores declared without it match
    assert on.spec().options["stay_after_delivery"] is True
    assert on.spec().revision == off.spec().revision == 2  # the default kitchen is unchanged
    json.dumps(on.spec().as_dict())


def test_a_staying_agent_is_paid_once_then_nothing_and_still_hands_over_an_item() -> None:
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"], stay_after_delivery=True)
    start(env, positions={"agent_0": (1, 2), "agent_1": (4, 4)},
          items=[*SALAD_ITEMS, ("bread", (0, 4))])  # the bread only the left room reaches
    for t, action in enumerate(SALAD_SCRIPT, start=1):  # the same rewards as without the option
        _, rewards, terms, truncs, infos = env.step({"agent_0": action, "agent_1": STAY})
        assert rewards["agent_0"] == pytest.approx(SALAD_BONUS.get(t, 0.0) - TIME), t
    assert infos["agent_0"]["completed"] is True and infos["agent_0"]["subgoals_done"] == 5
    assert terms == {"agent_0": False, "agent_1": False}
    assert truncs == {"agent_0": False, "agent_1": False}
    assert env.agents == ["agent_0", "agent_1"]
    assert where(env, "agent_0") == (2, 1) and env.layout()["holding"]["agent_0"] is None
    assert env.task_observation("agent_1")[L["others"], 2, 1] == 1  # still seen where it stands

    # To (1, 4), pick up the bread at (0, 4), to (2, 4), put it on the shared counter (3, 4);
    # agent_1, at (4, 4), takes it in the same step (interactions run in agent order).
    script = [(LEFT, STAY), (DOWN, STAY), (DOWN, STAY), (DOWN, STAY), (LEFT, STAY),
              (RIGHT, STAY), (RIGHT, LEFT)]
    for a0, a1 in script:
        obs, rewards, terms, truncs, infos = env.step({"agent_0": a0, "agent_1": a1})
        assert rewards["agent_0"] == 0.0  # no time penalty, no nodes: its task is over
        assert rewards["agent_1"] == pytest.approx(-TIME)
        assert infos["agent_0"]["completed"] is True and not terms["agent_0"]
    assert where(env, "agent_0") == (2, 4)
    assert env.layout()["holding"] == {"agent_0": None, "agent_1": "bread"}
    assert obs["agent_0"][L["self"], 2, 4] == 1 and obs["agent_1"][L["others"], 2, 4] == 1
    gi = env.goal_inference_observation("agent_0")
    assert [gi[k][L["self"], x, 4] for k, x in enumerate((1, 2, 2))] == [1, 1, 1]


def test_a_staying_agent_cannot_deliver_a_second_dish() -> None:
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"], stay_after_delivery=True)
    start(env, positions={"agent_0": (2, 1), "agent_1": (5, 1)},
          items=[SALAD_PLATE, ("plate[lettuce,tomato]", (3, 2))])
    paid = [env.step({"agent_0": a, "agent_1": STAY})[1]["agent_0"] for a in (RIGHT, UP)]
    assert paid == pytest.approx([-TIME, 20.0 - TIME])  # (the nodes held at reset: no node reward)
    for action in (DOWN, RIGHT, UP, UP):  # the second dish, back to the delivery square, deliver
        _, rewards, terms, truncs, infos = env.step({"agent_0": action, "agent_1": STAY})
        assert rewards["agent_0"] == 0.0 and not terms["agent_0"] and not truncs["agent_0"]
    assert env.layout()["holding"]["agent_0"] == "plate[lettuce,tomato]"  # refused, still held
    assert env.agents == ["agent_0", "agent_1"] and infos["agent_0"]["completed"] is True


@pytest.mark.parametrize("wait", [0, 1])
def test_staying_agents_all_terminate_once_every_agent_has_delivered(wait: int) -> None:
    # agent_0 delivers at step 2 (wait 0) or together with agent_1 at step 3 (wait 1).
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"], stay_after_delivery=True)
    start(env, positions={"agent_0": (2, 1), "agent_1": (5, 1)}, items=[SALAD_PLATE, CARROT_PLATE])
    plan0 = [STAY] * wait + [RIGHT, UP] + [STAY] * (1 - wait)
    plan1 = [UP, LEFT, UP]  # take the dish at (5, 0), to (4, 1), deliver at (4, 0)
    for t, (a0, a1) in enumerate(zip(plan0, plan1, strict=True), start=1):
        _, rewards, terms, truncs, infos = env.step({"agent_0": a0, "agent_1": a1})
        delivered0 = t == 2 + wait
        assert rewards["agent_0"] == pytest.approx(
            0.0 if t > 2 + wait else (20.0 if delivered0 else 0.0) - TIME
        ), t
        if t < 3:
            assert env.agents == ["agent_0", "agent_1"] and not any(terms.values()), t
    assert rewards["agent_1"] == pytest.approx(20.0 - TIME)
    assert terms == {"agent_0": True, "agent_1": True}
    assert truncs == {"agent_0": False, "agent_1": False}
    assert infos["agent_0"]["completed"] is infos["agent_1"]["completed"] is True
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_staying_agents_are_truncated_at_the_step_limit() -> None:
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"], stay_after_delivery=True,
                  max_steps=4)
    start(env, positions={"agent_0": (2, 1), "agent_1": (5, 1)}, items=[SALAD_PLATE])
    for t, a0 in enumerate((RIGHT, UP, STAY, DOWN), start=1):
        _, rewards, terms, truncs, infos = env.step({"agent_0": a0, "agent_1": STAY})
        assert truncs == {"agent_0": t == 4, "agent_1": t == 4}, t
        assert terms == {"agent_0": False, "agent_1": False}, t
    assert rewards == {"agent_0": 0.0, "agent_1": pytest.approx(-5.0 / 4)}
    assert infos["agent_0"]["completed"] is True and infos["agent_1"]["completed"] is False
    assert env.agents == []


def test_a_staying_agent_still_blocks_others_and_is_drawn() -> None:
    env = kitchen(n_agents=3, goals=[None, "bread_carrot", None], stay_after_delivery=True,
                  render_mode="ansi")
    start(env, positions={"agent_0": (1, 3), "agent_1": (5, 1), "agent_2": (4, 3)},
          items=[CARROT_PLATE])
    for a1, a2 in ((UP, UP), (LEFT, STAY), (UP, STAY), (STAY, UP)):  # agent_1 delivers at (4, 1)
        _, rewards, *_ = env.step({"agent_0": STAY, "agent_1": a1, "agent_2": a2})
    assert rewards["agent_1"] == 0.0 and env.agents == ["agent_0", "agent_1", "agent_2"]
    assert where(env, "agent_1") == (4, 1) and where(env, "agent_2") == (4, 2)  # blocked by it
    text = env.render()
    assert isinstance(text, str) and text.splitlines()[1][6 * 4:6 * 4 + 2] == ".1"
    assert env.interaction_observation("agent_0", "agent_1")[L["others"], 4, 1] == 1


# ------------------------------------------------------------------------- movement


def test_collisions_are_resolved_the_same_whatever_the_order() -> None:
    env = kitchen(n_agents=4)
    right = {"agent_1": (4, 2), "agent_2": (6, 2), "agent_3": (7, 5)}
    start(env, positions={"agent_0": (2, 2), **right})
    # agent_1 and agent_2 both head for (5, 2): neither moves; agent_0 walks into the counter.
    env.step({"agent_0": RIGHT, "agent_1": RIGHT, "agent_2": LEFT, "agent_3": STAY})
    assert env.layout()["agents"] == {"agent_0": (2, 2), **right}

    start(env, positions={"agent_0": (2, 2), "agent_1": (4, 2), "agent_2": (5, 2),
                          "agent_3": (6, 2)})
    env.step({"agent_0": STAY, "agent_1": RIGHT, "agent_2": LEFT, "agent_3": STAY})  # a swap
    assert (where(env, "agent_1"), where(env, "agent_2")) == ((4, 2), (5, 2))
    env.step({"agent_0": STAY, "agent_1": RIGHT, "agent_2": RIGHT, "agent_3": STAY})  # blocked
    assert [where(env, a) for a in ("agent_1", "agent_2", "agent_3")] == [(4, 2), (5, 2), (6, 2)]
    env.step({"agent_0": STAY, "agent_1": RIGHT, "agent_2": RIGHT, "agent_3": RIGHT})  # a train
    assert [where(env, a) for a in ("agent_1", "agent_2", "agent_3")] == [(5, 2), (6, 2), (7, 2)]
    env.step({"agent_0": STAY, "agent_1": UP, "agent_2": DOWN, "agent_3": RIGHT})
    assert [where(env, a) for a in ("agent_1", "agent_2", "agent_3")] == [(5, 1), (6, 3), (7, 2)]


def test_an_ingredient_handed_over_the_shared_counter() -> None:
    env = kitchen(n_agents=2, goals=["cucumber_onion", "bread_tomato"])
    start(env, positions={"agent_0": (1, 2), "agent_1": (4, 1)},
          items=[("tomato", (0, 2)), ("bread", (8, 1))])
    env.step({"agent_0": LEFT, "agent_1": STAY})  # the left agent picks up the tomato
    obs, *_ = env.step({"agent_0": RIGHT, "agent_1": DOWN})
    assert obs["agent_0"][L["fresh_tomato"], 2, 2] == 1  # carried along
    assert obs["agent_0"][L["others"], 4, 2] == 1  # the right agent, seen across the counter
    env.step({"agent_0": RIGHT, "agent_1": STAY})  # put it on the shared counter
    assert ("tomato", (3, 2)) in env.layout()["items"]
    obs, *_ = env.step({"agent_0": STAY, "agent_1": LEFT})  # the right agent takes it
    assert env.layout()["holding"] == {"agent_0": None, "agent_1": "tomato"}
    assert obs["agent_1"][L["fresh_tomato"], 4, 2] == 1 and obs["agent_1"][L["self"], 4, 2] == 1
    assert obs["agent_1"][L["fresh_tomato"]].sum() == 1

    # In one step: the left agent puts it down first (agent order), the right one picks it up.
    env.reset(options={"positions": {"agent_0": (1, 2), "agent_1": (4, 2)},
                       "items": [("tomato", (0, 2))]})
    env.step({"agent_0": LEFT, "agent_1": STAY})
    env.step({"agent_0": RIGHT, "agent_1": STAY})
    env.step({"agent_0": RIGHT, "agent_1": LEFT})
    assert env.layout()["holding"] == {"agent_0": None, "agent_1": "tomato"}


# ------------------------------------------------------------------------ scenarios


def _needs(goal: str) -> tuple[str, str]:
    return RECIPES[goal]


def _cells_of(items: list[tuple[str, tuple[int, int]]], name: str) -> set[int]:
    return {cell(*xy) for item, xy in items if item == name}


@pytest.mark.parametrize("n_agents", [2, 4])
def test_interaction_scenario_puts_one_needed_ingredient_on_the_left(n_agents: int) -> None:
    env = kitchen(n_agents=n_agents, scenario="interaction")
    for seed in range(40):
        start(env, seed=seed)
        items = env.layout()["items"]
        goals = env.agent_goals
        assert len(items) == 2 * n_agents
        for ingredient in _needs(goals["agent_0"]):
            assert _cells_of(items, ingredient) & LEFT_REACH, (seed, ingredient)
        for agent in env.possible_agents[1:]:
            a, b = _needs(goals[agent])
            assert (_cells_of(items, a) | _cells_of(items, b)) & LEFT_ONLY, (seed, agent)
        if n_agents == 2:  # one of the right agent's ingredients on the left, the other right
            a, b = _needs(goals["agent_1"])
            on_left = [bool(_cells_of(items, x) & LEFT_ONLY) for x in (a, b)]
            assert sum(on_left) >= 1
            assert any(_cells_of(items, x) & RIGHT_REACH for x in (a, b))


def test_task_scenario_keeps_every_ingredient_reachable_by_its_agent() -> None:
    env = kitchen(n_agents=2, scenario="task")
    for seed in range(40):
        start(env, seed=seed)
        items = env.layout()["items"]
        goals = env.agent_goals
        for ingredient in _needs(goals["agent_0"]):
            assert _cells_of(items, ingredient) & LEFT_REACH, (seed, ingredient)
        right = _needs(goals["agent_1"])
        for ingredient in right:
            assert _cells_of(items, ingredient) & RIGHT_REACH, (seed, ingredient)
        on_left_only = {name for name, xy in items if cell(*xy) in LEFT_ONLY}
        assert on_left_only <= set(_needs(goals["agent_0"]))
        # the left room's right-side ingredients can only be on the shared column
        for name, xy in items:
            if name in ("tomato", "watermelon") and cell(*xy) in LEFT_REACH:
                assert xy[0] == 3


def test_reset_option_scenario_overrides_the_constructor() -> None:
    env = kitchen(n_agents=2, goals=["tomato_lettuce", "bread_carrot"])
    start(env, seed=3, scenario="interaction")
    items = env.layout()["items"]
    assert (_cells_of(items, "bread") | _cells_of(items, "carrot")) & LEFT_ONLY


# ---------------------------------------------------------------------------- views


def test_the_three_views_shapes_and_meaning() -> None:
    env = kitchen(n_agents=3)
    obs, _ = start(env, positions={"agent_0": (1, 1), "agent_1": (4, 1), "agent_2": (7, 5)})
    spec = env.spec()
    assert spec.observation_shapes == {"task": (27, 9, 7), "interaction": (27, 9, 7),
                                       "goal_inference": (3, 27, 9, 7)}
    assert spec.action_count == 5 and spec.goals == GOALS and spec.max_agents == 4
    json.dumps(spec.as_dict())
    assert env.observation_space("agent_1").shape == (27, 9, 7)

    task = env.task_observation("agent_0")
    np.testing.assert_array_equal(task, obs["agent_0"])
    assert task[L["others"]].sum() == 2
    pair = env.interaction_observation("agent_0", "agent_2")
    assert pair.shape == (27, 9, 7) and pair.dtype == np.float32
    assert pair[L["others"]].sum() == 1 and pair[L["others"], 7, 5] == 1
    assert pair[L["self"], 1, 1] == 1
    np.testing.assert_array_equal(np.delete(pair, L["others"], 0), np.delete(task, L["others"], 0))

    history = [env.task_observation("agent_1")]
    gi = env.goal_inference_observation("agent_1")
    assert gi.shape == (3, 27, 9, 7) and gi.dtype == np.float32
    for k in range(3):  # at the start the first observation repeats
        np.testing.assert_array_equal(gi[k], history[0])
    for t, action in enumerate([DOWN, DOWN, RIGHT, RIGHT], start=1):
        obs, *_ = env.step({"agent_0": STAY, "agent_1": action, "agent_2": UP})
        history.append(obs["agent_1"])
        gi = env.goal_inference_observation("agent_1")
        expected = [history[max(0, t - 2)], history[max(0, t - 1)], history[t]]
        np.testing.assert_array_equal(gi, np.stack(expected))
    assert where(env, "agent_1") == (6, 3)
    assert gi[0][L["self"], 4, 3] == 1 and gi[2][L["self"], 6, 3] == 1


def test_returned_observations_are_independent_copies() -> None:
    env = kitchen(n_agents=2)
    obs, _ = start(env)
    obs["agent_1"][:] = 7.0
    assert env.task_observation("agent_1").max() == 1.0
    assert env.goal_inference_observation("agent_1").max() == 1.0


def test_view_errors_name_the_agent() -> None:
    env = kitchen(n_agents=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.task_observation("agent_0")
    start(env)
    with pytest.raises(ValueError, match="'agent_7'"):
        env.task_observation("agent_7")
    with pytest.raises(ValueError, match="'agent_1' twice"):
        env.interaction_observation("agent_1", "agent_1")
    with pytest.raises(ValueError, match="other agent 'bob'"):
        env.interaction_observation("agent_0", "bob")


# ------------------------------------------------------------------------- seeding


def _rollout(env: CookingEnv, seed: int, steps: int) -> list[Any]:
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    trace: list[Any] = [obs, infos]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: int(rng.integers(5)) for a in env.agents}
        trace.append(env.step(actions))
    return trace


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def test_same_seed_same_episode_other_seed_other_episode() -> None:
    one = kitchen(n_agents=3, scenario="interaction")
    two = kitchen(n_agents=3, scenario="interaction")
    assert _same(_rollout(one, 11, 300), _rollout(two, 11, 300))
    layouts = set()
    for seed in range(6):
        one.reset(seed=seed)
        layouts.add(json.dumps([one.agent_goals, one.layout()], sort_keys=True))
    assert len(layouts) == 6
    one.reset(seed=5)
    first = one.layout()
    one.reset()  # unseeded resets continue the seeded generator
    one.reset(seed=5)
    assert one.layout() == first


# -------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"n_agents": 0}, "'n_agents' must be between 1 and 4, got 0"),
        ({"n_agents": 5}, "got 5"),
        ({"n_agents": "2"}, "'n_agents' must be an integer, got '2'"),
        ({"n_agents": True}, "got True"),
        ({"scenario": "party"}, "'party'"),
        ({"max_steps": 0}, "'max_steps' must be at least 1, got 0"),
        ({"node_reward": "five"}, "'node_reward' must be a number, got 'five'"),
        ({"time_penalty": float("nan")}, "'time_penalty' must be finite"),
        ({"render_mode": "human"}, "'human'"),
        ({"stay_after_delivery": "yes"}, "'stay_after_delivery' must be true or false, got 'yes'"),
        ({"stay_after_delivery": 1}, "'stay_after_delivery' must be true or false, got 1"),
        ({"stay_after_delivery": None}, "'stay_after_delivery'"),
        ({"colour": "red"}, "unknown cooking option 'colour'"),
        ({"goals": ["tomato_lettuce", "pizza"]}, "unknown goal 'pizza'"),
        ({"goals": ["bread_tomato", None]}, "'bread_tomato' cannot be cooked by agent_0"),
        ({"goals": {"agent_1": "apple_watermelon"}}, "'apple_watermelon' cannot be cooked by"),
        ({"goals": ["tomato_lettuce"]}, "1 goals given for 2 agents"),
        ({"goals": {"agent_9": "bread_tomato"}}, "unknown agent 'agent_9'"),
        ({"goals": "tomato_lettuce"}, "mapping agent"),
    ],
)
def test_bad_options_are_named(options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("[", r"\[")):
        make("cooking", **options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"goals": {"agent_1": "tomato_lettuce"}}, "'tomato_lettuce' cannot be cooked by agent_1"),
        ({"goals": {"agent_0": "soup"}}, "unknown goal 'soup'"),
        ({"scenario": "solo"}, "'solo'"),
        ({"positions": {"agent_0": (5, 2)}}, "not a floor cell of the left room"),
        ({"positions": {"agent_1": (4, 2), "agent_2": (4, 2)}}, "two agents at"),
        ({"positions": {"agent_1": (9, 2)}}, "outside"),
        ({"positions": {"agent_1": "here"}}, "'here'"),
        ({"items": [("tomato", (1, 1))]}, "not on a counter or cutting board"),
        ({"items": [("tomato", (3, 1)), ("bread", (3, 1))]}, "two items at"),
        ({"items": [("sushi", (3, 1))]}, "unknown item 'sushi'"),
        ({"items": [("plate[bread,sushi]", (3, 1))]}, "unknown item 'plate.bread,sushi.'"),
        ({"items": "tomato"}, "'items' must be a list"),
    ],
)
def test_bad_reset_options_are_named_and_change_nothing(
    options: dict[str, Any], message: str
) -> None:
    env = kitchen(n_agents=3)
    start(env, seed=1)
    before = (env.layout(), env.agent_goals)
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)
    assert (env.layout(), env.agent_goals) == before


def test_unknown_reset_option_warns() -> None:
    env = kitchen(n_agents=1)
    with pytest.warns(UserWarning, match="unknown reset option 'goal'"):
        env.reset(seed=0, options={"goal": "tomato_lettuce"})


@pytest.mark.parametrize("action", [5, -1, 1.5, "up", None])
def test_invalid_action_is_named_and_changes_nothing(action: Any) -> None:
    env = kitchen(n_agents=2)
    start(env, positions={"agent_0": (1, 2), "agent_1": (5, 3)})
    with pytest.raises(ValueError, match=f"invalid action {action!r} for agent_1"):
        env.step({"agent_0": RIGHT, "agent_1": action})
    assert env.layout()["agents"] == {"agent_0": (1, 2), "agent_1": (5, 3)}
    numpy_actions: dict[str, Any] = {"agent_0": np.int64(RIGHT), "agent_1": np.array(UP)}
    env.step(numpy_actions)  # numpy integers are fine
    assert env.layout()["agents"] == {"agent_0": (2, 2), "agent_1": (5, 2)}


def test_missing_or_unknown_agent_in_actions() -> None:
    env = kitchen(n_agents=2)
    start(env)
    with pytest.raises(ValueError, match="no action for live agent 'agent_1'"):
        env.step({"agent_0": STAY})
    with pytest.raises(ValueError, match="unknown agent 'agent_5'"):
        env.step({"agent_0": STAY, "agent_5": STAY})
    with pytest.raises(ValueError, match="unknown agent 'ghost'"):
        env.step({"agent_0": STAY, "ghost": STAY})


# ------------------------------------------------------------------ goals and rendering


def test_goals_fixed_random_and_per_episode() -> None:
    env = kitchen(n_agents=4, goals={"agent_2": "bread_pepper"})
    seen: dict[str, set[str]] = {a: set() for a in env.possible_agents}
    for seed in range(30):
        _, infos = start(env, seed=seed)
        for agent, info in infos.items():
            seen[agent].add(info["goal"])
    assert seen["agent_0"] == {"tomato_lettuce", "cucumber_onion", "apple_watermelon"}
    assert seen["agent_1"] == {"bread_tomato", "bread_carrot", "bread_banana", "bread_pepper"}
    assert seen["agent_2"] == {"bread_pepper"}
    _, infos = start(env, goals={"agent_0": "cucumber_onion", "agent_2": "bread_banana"})
    assert infos["agent_0"]["goal"] == "cucumber_onion"
    assert infos["agent_2"]["goal"] == "bread_banana"
    _, infos = start(env)
    assert infos["agent_2"]["goal"] == "bread_pepper"  # the reset option held for one episode
    assert env.spec().options["goals"] == {"agent_2": "bread_pepper"}


def test_render_rgb_and_text() -> None:
    env = kitchen(n_agents=2, render_mode="rgb_array")
    start(env, positions={"agent_0": (1, 2), "agent_1": (5, 3)}, items=[("tomato", (3, 2))])
    image = env.render()
    assert isinstance(image, np.ndarray)
    assert image.shape == (224, 288, 3) and image.dtype == np.uint8
    assert tuple(image[2 * 32 + 3, 1 * 32 + 3]) == (40, 80, 220)  # agent_0's border colour
    env.step({"agent_0": DOWN, "agent_1": STAY})
    moved = env.render()
    assert isinstance(moved, np.ndarray) and not np.array_equal(image, moved)

    text_env = kitchen(n_agents=2, render_mode="ansi")
    start(text_env, positions={"agent_0": (1, 2), "agent_1": (5, 3)}, items=[("tomato", (3, 2))])
    text = text_env.render()
    assert isinstance(text, str)
    lines = text.splitlines()
    assert len(lines) == 7
    def at(x: int, y: int) -> str:  # each cell is 5 characters wide, then a space
        return lines[y][6 * x:6 * x + 5].rstrip()

    assert [at(x, 2) for x in range(4)] == ["#", ".0", ".", "# t"]
    assert at(5, 3) == ".1" and at(3, 3) == "K"


# -------------------------------------------------------------------------- PettingZoo


@pytest.mark.parametrize("n_agents", [1, 2, 3, 4])
def test_pettingzoo_conformance(n_agents: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports its findings as warnings
        # ... and passes an unknown reset option on purpose
        warnings.filterwarnings("ignore", message="unknown reset option")
        parallel_api_test(kitchen(n_agents=n_agents, scenario="interaction"), num_cycles=1000)
    parallel_seed_test(lambda: kitchen(n_agents=n_agents), num_cycles=500)


def test_pettingzoo_conformance_staying_after_delivery() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message="unknown reset option")
        parallel_api_test(kitchen(n_agents=2, stay_after_delivery=True), num_cycles=1000)
    parallel_seed_test(lambda: kitchen(n_agents=2, stay_after_delivery=True), num_cycles=500)


def test_a_dispenser_can_hold_a_fixed_number_of_plates_per_agent_of_its_room() -> None:
    def plates_taken(env: CookingEnv) -> int:
        """Take a plate at (0, 3), leave it on a free counter next to the left room, again."""
        start(env, positions={"agent_0": (1, 3)}, items=[])
        for put_down in ((UP, LEFT, DOWN), (DOWN, LEFT, UP), (DOWN, DOWN, LEFT, UP, UP)):
            env.step({"agent_0": LEFT})  # the dispenser
            for action in put_down:  # to (0, 2), (0, 4), (0, 5) when holding a plate
                env.step({"agent_0": action})
        layout = env.layout()
        return sum(name == "plate" for name, _ in layout["items"]) + (layout["holding"]["agent_0"] == "plate")

    assert plates_taken(kitchen(n_agents=1)) == 3  # unlimited by default
    env = kitchen(n_agents=1, plates_per_agent=1)
    assert plates_taken(env) == 1
    assert plates_taken(env) == 1  # the stock is per episode
    assert plates_taken(kitchen(n_agents=1, plates_per_agent=2)) == 2
    assert env.spec().options["plates_per_agent"] == 1
    assert "plates_per_agent" not in kitchen(n_agents=1).spec().options
    # The right room's dispenser serves its three agents: three plates, then none.
    env = kitchen(n_agents=4, plates_per_agent=1)
    start(env, positions={"agent_0": (1, 3), "agent_1": (7, 3), "agent_2": (4, 1), "agent_3": (4, 5)},
          items=[])
    still = {"agent_0": STAY, "agent_2": STAY, "agent_3": STAY}
    # From (7, 3): a plate from (8, 3), then onto (8, 2), the board (8, 4), (8, 5), and once more.
    for put_down in ((UP, RIGHT, DOWN), (DOWN, RIGHT, UP), (DOWN, DOWN, RIGHT, UP, UP), ()):
        for action in (RIGHT, *put_down):
            env.step({**still, "agent_1": action})
    layout = env.layout()
    assert sum(name == "plate" for name, _ in layout["items"]) == 3
    assert layout["holding"]["agent_1"] is None  # the fourth ask found the dispenser empty
    with pytest.raises(ValueError, match="plates_per_agent"):
        kitchen(n_agents=1, plates_per_agent=0)
