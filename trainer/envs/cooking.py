"""The split kitchen of the paper's Fig. 4 as a PettingZoo parallel environment.

A 9 × 7 kitchen (``docs/env-cooking.md``): the focal
agent ``agent_0`` alone in the left room, up to three agents in the right room, the counter column
x = 3 between them on which items can be handed over. Each agent cooks its own recipe (its goal):
two ingredients chopped on a cutting board, both put on one plate from a dish rack, the plate
delivered on a delivery square.

The world state lives in small integer tables (one entry per cell and per agent) and in a float32
layer stack that every interaction updates in place, so a step costs a few dozen Python operations
and one array copy per observation.

The rules of the kitchen are one module on purpose: a step resolves moves, hand-overs, chopping,
plating and delivery in a fixed order that docs/env-cooking.md gives, and the code reads in that
order against it.
"""

from __future__ import annotations

import math
import operator
import warnings
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from trainer.envs.base import GI_HISTORY, CoexistEnvMixin, EnvSpec

# --------------------------------------------------------------------------------------------
# The map. x to the right, y down; cells are indexed flat as x * HEIGHT + y, which is also the
# memory order of an observation's (x, y) plane.

WIDTH, HEIGHT = 9, 7
CELLS = WIDTH * HEIGHT
MAP_ROWS = (
    "##D#D##D#",
    "K..#....#",
    "#..#....#",
    "P..K....P",
    "#..#....K",
    "#..#....#",
    "####D##D#",
)
"""``#`` counter, ``.`` floor, ``K`` cutting board, ``P`` plate dispenser, ``D`` delivery square."""

FLOOR, COUNTER, BOARD, DISPENSER, DELIVERY = range(5)
_STATION_OF_CHAR = {".": FLOOR, "#": COUNTER, "K": BOARD, "P": DISPENSER, "D": DELIVERY}
STATION = tuple(_STATION_OF_CHAR[MAP_ROWS[c % HEIGHT][c // HEIGHT]] for c in range(CELLS))
"""The station type of every flat cell."""

LEFT_FLOOR = tuple(x * HEIGHT + y for x in (1, 2) for y in range(1, 6))
RIGHT_FLOOR = tuple(x * HEIGHT + y for x in (4, 5, 6, 7) for y in range(1, 6))

ACTION_NAMES = ("stay", "left", "right", "down", "up")
_STEP = (0, -HEIGHT, HEIGHT, 1, -1)  # flat-index offset of each action
N_ACTIONS = len(ACTION_NAMES)


def _cell(x: int, y: int) -> int:
    return x * HEIGHT + y


def _xy(cell: int) -> tuple[int, int]:
    return cell // HEIGHT, cell % HEIGHT


def _reach(floor: Iterable[int]) -> frozenset[int]:
    """The item-holding cells (counters and boards) next to some cell of ``floor``."""
    out = set()
    for c in floor:
        for d in _STEP[1:]:
            if STATION[c + d] in (COUNTER, BOARD):
                out.add(c + d)
    return frozenset(out)


_SPAWN = frozenset(c for c in range(CELLS) if STATION[c] == COUNTER)
_DISPENSERS = tuple(c for c in range(CELLS) if STATION[c] == DISPENSER)
LEFT_REACH = _reach(LEFT_FLOOR) & _SPAWN
"""Counters the left room reaches (x 0–3, the shared column included)."""
RIGHT_REACH = _reach(RIGHT_FLOOR) & _SPAWN
"""Counters the right room reaches (x 3–8, the shared column included)."""
LEFT_ONLY = LEFT_REACH - RIGHT_REACH

# --------------------------------------------------------------------------------------------
# Ingredients and recipes.

INGREDIENTS = (
    "lettuce", "onion", "apple", "cucumber", "bread",
    "tomato", "banana", "watermelon", "pepper", "carrot",
)
N_INGREDIENTS = len(INGREDIENTS)
_LEFT_SIDE = frozenset({"lettuce", "onion", "apple", "cucumber", "bread"})
_RIGHT_SIDE = frozenset({"tomato", "banana", "watermelon", "pepper", "carrot", "bread"})
"""Where each ingredient spawns: left side x 0–3, right side x 3–8 (bread on both)."""
_SPAWN_CELLS = tuple(
    frozenset(
        c for c in _SPAWN
        if (name in _LEFT_SIDE and c // HEIGHT <= 3) or (name in _RIGHT_SIDE and c // HEIGHT >= 3)
    )
    for name in INGREDIENTS
)
"""Per ingredient, the counters of its side(s) of the kitchen."""

RECIPES: dict[str, tuple[str, str]] = {
    "tomato_lettuce": ("tomato", "lettuce"),
    "cucumber_onion": ("cucumber", "onion"),
    "apple_watermelon": ("apple", "watermelon"),
    "bread_tomato": ("bread", "tomato"),
    "bread_carrot": ("bread", "carrot"),
    "bread_banana": ("bread", "banana"),
    "bread_pepper": ("bread", "pepper"),
}
GOALS = tuple(RECIPES)
LEFT_GOALS = GOALS[:3]
"""Recipes the left room can cook (the focal agent's goals)."""
RIGHT_GOALS = GOALS[3:]
"""Recipes the right room can cook."""

NODES = ("first chopped", "second chopped", "one on a plate", "both on one plate")
"""A recipe's nodes, each a predicate on the world; an agent's sub-goals are these plus delivery.

The plate nodes count, as CookingZoo's recipe tree does, how much of the dish one plate holds: a
second plate with the other ingredient earns nothing. (Revision 1 had a node per ingredient on any
plate; two half-dishes on two plates then earned as much as one, and no move leads on from there:
nothing comes off a plate. Most right-room task runs ended in that state and never delivered.)"""
SUBGOALS_TOTAL = len(NODES) + 1
REVISION = 2
"""The environment's revision: bumped when a change alters what training learns (see ``EnvSpec``)."""

# --------------------------------------------------------------------------------------------
# Observation layers. Item codes double as layer indices: fresh ingredient t is code t, chopped
# ingredient t is code N_INGREDIENTS + t.

LAYERS = (
    *(f"fresh_{name}" for name in INGREDIENTS),
    *(f"chopped_{name}" for name in INGREDIENTS),
    "plate",
    "counter",
    "cutting_board",
    "plate_dispenser",
    "delivery",
    "self",
    "others",
)
N_LAYERS = len(LAYERS)
L_PLATE = 2 * N_INGREDIENTS
L_SELF = LAYERS.index("self")
L_OTHERS = LAYERS.index("others")
OBS_SHAPE = (N_LAYERS, WIDTH, HEIGHT)

_STATIC = np.zeros((N_LAYERS, CELLS), dtype=np.float32)
for _c, _s in enumerate(STATION):
    if _s != FLOOR:
        _STATIC[L_PLATE + _s, _c] = 1.0  # counter, board, dispenser, delivery follow "plate"
_STATIC.setflags(write=False)

MAX_AGENTS = 4
SCENARIOS = ("task", "interaction")
OPTION_DEFAULTS: dict[str, Any] = {
    "n_agents": 2,
    "goals": None,
    "scenario": "task",
    "max_steps": 400,
    "node_reward": 5.0,
    "node_penalty": 5.0,
    "delivery_reward": 20.0,
    "time_penalty": 5.0,
    "render_mode": None,
    "plates_per_agent": None,
    "stay_after_delivery": False,
}
RESET_OPTIONS = ("goals", "scenario", "positions", "items")


class Plate:
    """A plate and the chopped ingredients on it (ingredient indices, at most two)."""

    __slots__ = ("contents",)

    def __init__(self, contents: Iterable[int] = ()) -> None:
        self.contents: list[int] = list(contents)


Item = int | Plate
"""An ingredient (its item code) or a plate."""


def item_name(item: Item) -> str:
    """The name of an item as ``layout()`` reports it and the ``items`` reset option takes it."""
    if isinstance(item, Plate):
        if not item.contents:
            return "plate"
        return "plate[" + ",".join(sorted(INGREDIENTS[t] for t in item.contents)) + "]"
    if item >= N_INGREDIENTS:
        return "chopped_" + INGREDIENTS[item - N_INGREDIENTS]
    return INGREDIENTS[item]


def parse_item(name: object) -> Item:
    """The item called ``name``: ``tomato``, ``chopped_tomato``, ``plate`` or ``plate[a,b]``."""
    if not isinstance(name, str):
        raise ValueError(f"item name must be a string, got {name!r}")
    if name == "plate":
        return Plate()
    if name.startswith("plate[") and name.endswith("]"):
        parts = [p.strip() for p in name[6:-1].split(",")]
        if len(parts) > 2 or any(p not in INGREDIENTS for p in parts):
            raise ValueError(
                f"unknown item {name!r}: a plate holds at most two of {', '.join(INGREDIENTS)}"
            )
        return Plate(INGREDIENTS.index(p) for p in parts)
    chopped = name.startswith("chopped_")
    base = name[len("chopped_"):] if chopped else name
    if base not in INGREDIENTS:
        raise ValueError(
            f"unknown item {name!r}; items are an ingredient ({', '.join(INGREDIENTS)}), "
            "'chopped_<ingredient>', 'plate' or 'plate[<ingredient>,<ingredient>]'"
        )
    return INGREDIENTS.index(base) + (N_INGREDIENTS if chopped else 0)


def env(**options: Any) -> CookingEnv:
    """Build the split kitchen; ``options`` as :class:`CookingEnv` takes them (names checked)."""
    unknown = sorted(set(options) - set(OPTION_DEFAULTS))
    if unknown:
        raise ValueError(
            f"unknown cooking option {unknown[0]!r}; known: {', '.join(OPTION_DEFAULTS)}"
        )
    return CookingEnv(**options)


def _check_int(name: str, value: object, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"option {name!r} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f"between {low} and {high}" if high is not None else f"at least {low}"
        raise ValueError(f"option {name!r} must be {bound}, got {value!r}")
    return int(value)


def _check_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"option {name!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"option {name!r} must be finite, got {value!r}")
    return float(value)


def _check_scenario(value: object) -> str:
    if value not in SCENARIOS:
        raise ValueError(f"option 'scenario' must be one of {', '.join(SCENARIOS)}, got {value!r}")
    return str(value)


def _check_xy(what: str, value: object) -> int:
    pair: Any = value
    try:
        x_raw, y_raw = pair
        x, y = operator.index(x_raw), operator.index(y_raw)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be an (x, y) pair of integers, got {value!r}") from None
    if not (0 <= x < WIDTH and 0 <= y < HEIGHT):
        raise ValueError(f"{what} {value!r} is outside the {WIDTH}×{HEIGHT} kitchen")
    return _cell(x, y)


class CookingEnv(ParallelEnv[str, np.ndarray, int], CoexistEnvMixin):
    """The split kitchen: ``agent_0`` in the left room, ``agent_1`` … ``agent_3`` in the right.

    Options (all keyword, defaults in ``OPTION_DEFAULTS``):
      n_agents: 1–4. goals: ``None`` (random each reset), a sequence with one recipe (or ``None``)
      per agent, or a mapping agent → recipe. scenario: ``"task"`` (every ingredient an agent needs
      is reachable by it) or ``"interaction"`` (one ingredient of each right-room agent only the
      left agent can reach). max_steps: the step limit (truncation). node_reward, node_penalty,
      delivery_reward: +5, 5, +20. time_penalty: the total time penalty, spread as
      ``time_penalty / max_steps`` per step. render_mode: ``None``, ``"rgb_array"`` or ``"ansi"``.
      plates_per_agent: ``None`` (each plate dispenser gives a plate whenever asked) or how many
      plates a dispenser gives per episode for each agent in its room (CookingZoo's dispenser
      holds one plate, for the one agent of its kitchen).
      stay_after_delivery: ``False`` (an agent that delivers is terminated and leaves the kitchen)
      or ``True``: it stays, empty-handed, and keeps acting with reward 0 (it is paid one delivery
      only); the episode ends when every agent has delivered or at ``max_steps``. For measuring
      what a finished focal agent could still do for the others.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "cooking_v0",
        "render_modes": ["rgb_array", "ansi"],
        "render_fps": 5,
        "is_parallelizable": True,
    }
    goals = GOALS
    coexistence_options: ClassVar[dict[str, Any]] = {"scenario": "interaction"}

    def __init__(
        self,
        n_agents: int = 2,
        goals: Sequence[str | None] | Mapping[str, str] | None = None,
        scenario: str = "task",
        max_steps: int = 400,
        node_reward: float = 5.0,
        node_penalty: float = 5.0,
        delivery_reward: float = 20.0,
        time_penalty: float = 5.0,
        render_mode: str | None = None,
        plates_per_agent: int | None = None,
        stay_after_delivery: bool = False,
    ) -> None:
        self.n_agents = _check_int("n_agents", n_agents, 1, MAX_AGENTS)
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.scenario = _check_scenario(scenario)
        self.max_steps = _check_int("max_steps", max_steps, 1)
        self.node_reward = _check_number("node_reward", node_reward)
        self.node_penalty = _check_number("node_penalty", node_penalty)
        self.delivery_reward = _check_number("delivery_reward", delivery_reward)
        self.time_penalty = _check_number("time_penalty", time_penalty)
        self.plates_per_agent = (None if plates_per_agent is None
                                 else _check_int("plates_per_agent", plates_per_agent, 1))
        if not isinstance(stay_after_delivery, bool):
            raise ValueError(
                f"option 'stay_after_delivery' must be true or false, got {stay_after_delivery!r}"
            )
        self.stay_after_delivery = stay_after_delivery
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"option 'render_mode' must be None, 'rgb_array' or 'ansi', got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._fixed_goals = self._parse_goals("goals", goals)
        self._goals_option = goals

        # One space object per agent (PettingZoo's seed test seeds each agent's space separately).
        self.observation_spaces = {
            a: gymnasium.spaces.Box(0.0, 1.0, OBS_SHAPE, np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: gymnasium.spaces.Discrete(N_ACTIONS) for a in self.possible_agents
        }
        self.agents: list[str] = []
        self._started = False
        self._t = 0

        n = self.n_agents
        self._pos = [-1] * n  # flat cell per agent, -1 once it has left the kitchen
        self._hand: list[Item | None] = [None] * n
        self._goal = [0] * n  # recipe index per agent
        self._recipe = [(0, 0)] * n  # ingredient indices per agent
        self._recipe_sorted = [[0, 0]] * n
        self._nodes = [0] * n  # bit mask of satisfied NODES per agent
        self._completed = [False] * n
        self._paid = [False] * n  # delivery reward paid (a staying agent is never paid twice)
        self._live: list[int] = []
        self._content: list[Item | None] = [None] * CELLS
        self._plates: list[Plate] = []
        self._plates_left: dict[int, int] = {}  # per dispenser cell, when plates_per_agent is set
        self._chopped = [0] * N_INGREDIENTS  # chopped ingredients in the world, per ingredient
        self._base = _STATIC.copy()  # static + item layers; agent layers stay zero here
        # The last GI_HISTORY world snapshots with the agents' positions, for the GI view.
        self._hist_base = np.zeros((GI_HISTORY, N_LAYERS, CELLS), dtype=np.float32)
        self._hist_pos = [[-1] * n for _ in range(GI_HISTORY)]
        self._slot = 0

    # ---------------------------------------------------------------- spaces and interface

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The task view: float32 in [0, 1], shape ``OBS_SHAPE`` = (27, 9, 7)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """Five actions: 0 stay, 1 left, 2 right, 3 down, 4 up."""
        return self.action_spaces[agent]

    def spec(self) -> EnvSpec:
        """The declared interface: view shapes, action count, goals, these options."""
        options = {
            "n_agents": self.n_agents,
            "scenario": self.scenario,
            "max_steps": self.max_steps,
            "node_reward": self.node_reward,
            "node_penalty": self.node_penalty,
            "delivery_reward": self.delivery_reward,
            "time_penalty": self.time_penalty,
        }
        if self.plates_per_agent is not None:  # only when set: stores declared without it match
            options["plates_per_agent"] = self.plates_per_agent
        if self.stay_after_delivery:  # likewise only when on
            options["stay_after_delivery"] = True
        if self._goals_option is not None:
            goals = self._goals_option
            options["goals"] = dict(goals) if isinstance(goals, Mapping) else list(goals)
        return EnvSpec(
            name="cooking",
            revision=REVISION,
            observation_shapes={
                "task": OBS_SHAPE,
                "interaction": OBS_SHAPE,
                "goal_inference": (GI_HISTORY, *OBS_SHAPE),
            },
            action_count=N_ACTIONS,
            goals=GOALS,
            options=options,
            max_agents=MAX_AGENTS,
        )

    @staticmethod
    def goals_for(agent: str) -> tuple[str, ...]:
        """The recipes ``agent`` can cook: the left room's for ``agent_0``, else the right's."""
        return LEFT_GOALS if agent == "agent_0" else RIGHT_GOALS

    @property
    def agent_goals(self) -> dict[str, str]:
        """Every agent's recipe in the current episode."""
        return {a: GOALS[self._goal[i]] for i, a in enumerate(self.possible_agents)}

    # ---------------------------------------------------------------- options

    def _parse_goals(self, what: str, goals: object) -> list[int | None]:
        """Recipe index (or None: random) per agent, checked against each agent's room."""
        out: list[int | None] = [None] * self.n_agents
        if goals is None:
            return out
        if isinstance(goals, Mapping):
            pairs = list(goals.items())
            for agent, _ in pairs:
                if agent not in self._index:
                    known = ", ".join(self.possible_agents)
                    raise ValueError(f"{what}: unknown agent {agent!r}; agents: {known}")
        elif isinstance(goals, Sequence) and not isinstance(goals, str):
            if len(goals) != self.n_agents:
                raise ValueError(
                    f"{what}: {len(goals)} goals given for {self.n_agents} agents ({goals!r})"
                )
            pairs = list(zip(self.possible_agents, goals, strict=True))
        else:
            raise ValueError(
                f"{what} must be a mapping agent → recipe or a sequence of recipes, got {goals!r}"
            )
        for agent, goal in pairs:
            if goal is None:
                continue
            if goal not in RECIPES:
                raise ValueError(f"{what}: unknown goal {goal!r}; known: {', '.join(GOALS)}")
            allowed = self.goals_for(agent)
            if goal not in allowed:
                room = "left" if agent == "agent_0" else "right"
                raise ValueError(
                    f"{what}: goal {goal!r} cannot be cooked by {agent} in the {room} room; "
                    f"its recipes: {', '.join(allowed)}"
                )
            out[self._index[agent]] = GOALS.index(goal)
        return out

    def _parse_positions(self, value: object) -> list[int | None]:
        out: list[int | None] = [None] * self.n_agents
        if not isinstance(value, Mapping):
            raise ValueError(f"reset option 'positions' must map agent → (x, y), got {value!r}")
        for agent, xy in value.items():
            if agent not in self._index:
                raise ValueError(
                    f"positions: unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}"
                )
            cell = _check_xy(f"positions[{agent!r}]", xy)
            room = LEFT_FLOOR if agent == "agent_0" else RIGHT_FLOOR
            if cell not in room:
                side = "left" if agent == "agent_0" else "right"
                raise ValueError(
                    f"positions: {agent} at {xy!r} is not a floor cell of the {side} room"
                )
            if cell in out:
                raise ValueError(f"positions: two agents at {xy!r}")
            out[self._index[agent]] = cell
        return out

    @staticmethod
    def _parse_items(value: object) -> list[tuple[int, Item]]:
        if isinstance(value, str | bytes) or not isinstance(value, Iterable):
            raise ValueError(
                f"reset option 'items' must be a list of (name, (x, y)), got {value!r}"
            )
        out: list[tuple[int, Item]] = []
        seen: set[int] = set()
        for entry in value:
            try:
                name, xy = entry
            except (TypeError, ValueError):
                raise ValueError(
                    f"items: each entry must be (name, (x, y)), got {entry!r}"
                ) from None
            item = parse_item(name)
            cell = _check_xy(f"items: position of {name!r}", xy)
            if STATION[cell] not in (COUNTER, BOARD):
                raise ValueError(f"items: {name!r} at {xy!r} is not on a counter or cutting board")
            if cell in seen:
                raise ValueError(f"items: two items at {xy!r}")
            seen.add(cell)
            out.append((cell, item))
        return out

    # ---------------------------------------------------------------- reset

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode. ``options``: ``goals``, ``scenario``, ``positions``, ``items``."""
        options = dict(options or {})
        for key in options:
            if key not in RESET_OPTIONS:
                # PettingZoo's API test passes arbitrary reset options, so warn rather than fail.
                warnings.warn(
                    f"unknown reset option {key!r} ignored; known: {', '.join(RESET_OPTIONS)}",
                    stacklevel=2,
                )
        goals = self._fixed_goals
        if options.get("goals") is not None:
            episode = self._parse_goals("reset option 'goals'", options["goals"])
            goals = [e if e is not None else f for e, f in zip(episode, goals, strict=True)]
        scenario = _check_scenario(options.get("scenario", self.scenario))
        positions = self._parse_positions(options["positions"]) if "positions" in options else None
        items = self._parse_items(options["items"]) if "items" in options else None

        if seed is not None or not hasattr(self, "np_random"):
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        rng = self.np_random

        n = self.n_agents
        for i in range(n):
            g = goals[i]
            if g is None:
                choices = LEFT_GOALS if i == 0 else RIGHT_GOALS
                g = GOALS.index(choices[int(rng.integers(len(choices)))])
            self._goal[i] = g
            a, b = RECIPES[GOALS[g]]
            self._recipe[i] = (INGREDIENTS.index(a), INGREDIENTS.index(b))
            self._recipe_sorted[i] = sorted(self._recipe[i])

        self._place_agents(positions, rng)
        self._hand = [None] * n
        self._completed = [False] * n
        self._paid = [False] * n
        self._content = [None] * CELLS
        self._plates = []
        if self.plates_per_agent is not None:  # agent_0 is the left room's, the others the right's
            right = n - 1
            self._plates_left = {c: self.plates_per_agent * (1 if c // HEIGHT <= 3 else right)
                                 for c in _DISPENSERS}
        self._chopped = [0] * N_INGREDIENTS
        self._base[:] = _STATIC
        if items is None:
            items = self._random_items(scenario, rng)
        for cell, item in items:
            self._content[cell] = item
            self._add_to_world(item)
            self._paint(item, cell, 1.0)
        self._nodes = [self._node_mask(i) for i in range(n)]

        self._t = 0
        self._started = True
        self._live = list(range(n))
        self.agents = list(self.possible_agents)
        for k in range(GI_HISTORY):
            self._hist_base[k] = self._base
            self._hist_pos[k] = list(self._pos)
        self._slot = 0
        obs = {a: self._view(self._slot, i, self._pos[i]) for i, a in enumerate(self.agents)}
        infos = {a: self._info(i) for i, a in enumerate(self.agents)}
        return obs, infos

    def _place_agents(self, positions: list[int | None] | None, rng: np.random.Generator) -> None:
        given = positions or [None] * self.n_agents
        taken = {c for c in given if c is not None}
        for i in range(self.n_agents):
            chosen = given[i]
            if chosen is not None:
                self._pos[i] = chosen
                continue
            free = [c for c in (LEFT_FLOOR if i == 0 else RIGHT_FLOOR) if c not in taken]
            cell = free[int(rng.integers(len(free)))]
            taken.add(cell)
            self._pos[i] = cell

    def _random_items(self, scenario: str, rng: np.random.Generator) -> list[tuple[int, Item]]:
        """One of each ingredient every agent's recipe needs, on counters the scenario allows."""
        wanted: list[tuple[frozenset[int], int]] = []  # (allowed cells, fresh ingredient)
        for i in range(self.n_agents):
            reach = LEFT_REACH if i == 0 else RIGHT_REACH
            needs = list(self._recipe[i])
            if scenario == "interaction" and i > 0:
                helped = needs.pop(int(rng.integers(2)))
                wanted.append((LEFT_ONLY, helped))
            for t in needs:
                wanted.append((reach & _SPAWN_CELLS[t], t))
        # The most constrained first, so that every request finds a free counter.
        order = sorted(range(len(wanted)), key=lambda k: len(wanted[k][0]))
        taken: set[int] = set()
        placed: list[tuple[int, Item]] = []
        for k in order:
            allowed, t = wanted[k]
            free = sorted(allowed - taken)
            cell = free[int(rng.integers(len(free)))]
            taken.add(cell)
            placed.append((cell, t))
        return placed

    def _add_to_world(self, item: Item) -> None:
        if isinstance(item, Plate):
            self._plates.append(item)
            for t in item.contents:
                self._chopped[t] += 1
        elif item >= N_INGREDIENTS:
            self._chopped[item - N_INGREDIENTS] += 1

    # ---------------------------------------------------------------- step

    def step(
        self, actions: dict[str, int]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Apply all live agents' actions at once: interactions first (agent order), then moves."""
        if not self.agents:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        live = self._live
        names = self.possible_agents
        if len(actions) != len(live):
            self._check_action_keys(actions)
        # Check every action before changing anything, so a bad one leaves the world as it was.
        chosen: list[tuple[int, int]] = []
        for i in live:
            try:
                raw = actions[names[i]]
            except KeyError:
                self._check_action_keys(actions)
                raise
            try:
                a = operator.index(raw)
            except TypeError:
                a = -1
            if not 0 <= a < N_ACTIONS:
                raise ValueError(
                    f"invalid action {raw!r} for {names[i]}; "
                    f"actions are 0–4 ({', '.join(ACTION_NAMES)})"
                )
            if a:
                chosen.append((i, a))
        pos = self._pos
        movers: list[tuple[int, int]] = []
        changed = False
        for i, a in chosen:
            target = pos[i] + _STEP[a]
            if STATION[target] == FLOOR:
                movers.append((i, target))
            elif self._interact(i, target):
                changed = True
        if movers:
            self._move(movers)

        self._t += 1
        truncate = self._t >= self.max_steps
        step_reward = -self.time_penalty / self.max_steps
        rewards: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        infos: dict[str, dict[str, Any]] = {}
        finished: list[int] = []
        completed = self._completed
        for i in live:
            name = names[i]
            done = completed[i]
            if done and self._paid[i]:  # delivered earlier and stayed: its own task is over
                rewards[name] = 0.0
                terminations[name] = False
                truncations[name] = truncate
                infos[name] = self._info(i)
                continue
            reward = step_reward
            if done:
                reward += self.delivery_reward
                self._paid[i] = True
                finished.append(i)
            elif changed:
                new = self._node_mask(i)
                old = self._nodes[i]
                if new != old:
                    reward += (
                        self.node_reward * (new & ~old).bit_count()
                        - self.node_penalty * (old & ~new).bit_count()
                    )
                    self._nodes[i] = new
            rewards[name] = reward
            terminations[name] = done
            truncations[name] = truncate and not done
            infos[name] = self._info(i)

        last_pos = {i: pos[i] for i in finished}
        if finished:
            if self.stay_after_delivery:
                # Nobody leaves; everyone terminates at once on the step the last dish is delivered.
                everyone = all(completed[i] for i in live)
                for i in live:
                    terminations[names[i]] = everyone
                    truncations[names[i]] = truncate and not everyone
                if everyone:
                    self._live = []
            else:
                for i in finished:
                    pos[i] = -1  # a finished agent leaves the kitchen (its hands are empty)
                self._live = [i for i in live if pos[i] >= 0]
        slot = self._slot = (self._slot + 1) % GI_HISTORY
        np.copyto(self._hist_base[slot], self._base)
        self._hist_pos[slot] = list(pos)
        observations = {
            names[i]: self._view(slot, i, last_pos.get(i, pos[i])) for i in live
        }
        if truncate:
            self._live = []
        self.agents = [names[i] for i in self._live]
        return observations, rewards, terminations, truncations, infos

    def _check_action_keys(self, actions: Mapping[str, object]) -> None:
        for name in actions:
            if name not in self._index:
                raise ValueError(
                    f"action for unknown agent {name!r}; agents: {', '.join(self.possible_agents)}"
                )
            if name not in self.agents:
                raise ValueError(f"action for {name}, which has finished this episode")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for live agent {missing[0]!r}")

    def _move(self, movers: list[tuple[int, int]]) -> None:
        """Simultaneous moves: a move succeeds when its target cell is, or becomes, free.

        Two agents heading for the same cell both stay; so do agents swapping places. The outcome
        does not depend on the agents' order.
        """
        if len(movers) > 1:
            targets = [t for _, t in movers]
            movers = [(i, t) for i, t in movers if targets.count(t) == 1]
        pos = self._pos
        occupied = {pos[i] for i in self._live}
        progress = True
        while movers and progress:
            progress = False
            waiting = []
            for i, target in movers:
                if target in occupied:
                    waiting.append((i, target))
                    continue
                occupied.discard(pos[i])
                occupied.add(target)
                held = self._hand[i]
                if held is not None:
                    self._paint(held, pos[i], 0.0)
                    self._paint(held, target, 1.0)
                pos[i] = target
                progress = True
            movers = waiting

    def _interact(self, i: int, cell: int) -> bool:
        """Agent ``i`` walks into non-floor ``cell``; True when the world changed."""
        station = STATION[cell]
        hand = self._hand[i]
        here = self._pos[i]
        if station == DISPENSER:
            if hand is not None:
                return False
            if self.plates_per_agent is not None:
                if not self._plates_left[cell]:
                    return False
                self._plates_left[cell] -= 1
            plate = Plate()
            self._plates.append(plate)
            self._hand[i] = plate
            self._base[L_PLATE, here] = 1.0
            return True
        if station == DELIVERY:
            if (not isinstance(hand, Plate) or sorted(hand.contents) != self._recipe_sorted[i]
                    or self._completed[i]):  # one delivery per agent (stay_after_delivery)
                return False
            self._paint(hand, here, 0.0)
            self._plates.remove(hand)
            for t in hand.contents:
                self._chopped[t] -= 1
            self._hand[i] = None
            self._completed[i] = True
            return True
        base = self._base
        content = self._content
        item = content[cell]
        if station == BOARD and type(item) is int and item < N_INGREDIENTS:
            base[item, cell] = 0.0
            base[item + N_INGREDIENTS, cell] = 1.0
            content[cell] = item + N_INGREDIENTS
            self._chopped[item] += 1
            return True
        if hand is None:
            if item is None:
                return False
            content[cell] = None
            self._hand[i] = item
            self._paint(item, cell, 0.0)
            self._paint(item, here, 1.0)
            return True
        if item is None:
            content[cell] = hand
            self._hand[i] = None
            self._paint(hand, here, 0.0)
            self._paint(hand, cell, 1.0)
            return True
        # Hand and cell both hold something: a chopped ingredient can join a plate with room.
        if type(hand) is int and hand >= N_INGREDIENTS and isinstance(item, Plate):
            if len(item.contents) >= 2:
                return False
            item.contents.append(hand - N_INGREDIENTS)
            self._hand[i] = None
            base[hand, here] = 0.0
            base[hand, cell] = 1.0
            return True
        if isinstance(hand, Plate) and type(item) is int and item >= N_INGREDIENTS:
            if len(hand.contents) >= 2:
                return False
            hand.contents.append(item - N_INGREDIENTS)
            content[cell] = None
            base[item, cell] = 0.0
            base[item, here] = 1.0
            return True
        return False

    def _paint(self, item: Item, cell: int, value: float) -> None:
        """Set ``item``'s layers at ``cell`` (a cell holds at most one item or one plate)."""
        base = self._base
        if isinstance(item, Plate):
            base[L_PLATE, cell] = value
            for t in item.contents:
                base[N_INGREDIENTS + t, cell] = value
        else:
            base[item, cell] = value

    def _node_mask(self, i: int) -> int:
        """Which of agent ``i``'s recipe NODES the world satisfies now, as a bit mask. A plate
        counts when it holds nothing outside the recipe; the best such plate sets the plate nodes."""
        a, b = self._recipe[i]
        mask = (1 if self._chopped[a] else 0) | (2 if self._chopped[b] else 0)
        for plate in self._plates:
            contents = plate.contents
            if not contents or not all(t in (a, b) for t in contents):
                continue
            if a in contents and b in contents:
                return mask | 12
            mask |= 4
        return mask

    def _info(self, i: int) -> dict[str, Any]:
        done = self._completed[i]
        return {
            "goal": GOALS[self._goal[i]],
            "subgoals_done": SUBGOALS_TOTAL if done else self._nodes[i].bit_count(),
            "subgoals_total": SUBGOALS_TOTAL,
            "completed": done,
        }

    # ---------------------------------------------------------------- views

    def _view(
        self, slot: int, i: int, self_cell: int, others: Iterable[int] | None = None
    ) -> np.ndarray:
        """The world at history ``slot`` seen by agent ``i`` standing at ``self_cell``."""
        out = self._hist_base[slot].copy()
        out[L_SELF, self_cell] = 1.0
        positions = self._hist_pos[slot]
        for j in range(self.n_agents) if others is None else others:
            if j != i and positions[j] >= 0:
                out[L_OTHERS, positions[j]] = 1.0
        return out.reshape(OBS_SHAPE)

    def _live_index(self, agent: str, role: str = "agent") -> int:
        if not self._started:
            raise RuntimeError("call reset() before asking for observations")
        i = self._index.get(agent)
        if i is None:
            raise ValueError(f"unknown {role} {agent!r}; agents: {', '.join(self.possible_agents)}")
        if self._pos[i] < 0:
            raise ValueError(f"{role} {agent!r} has finished and left the kitchen")
        return i

    def task_observation(self, agent: str) -> np.ndarray:
        """``agent``'s own view now, shape (27, 9, 7): "self" = it, "others" = every other agent."""
        i = self._live_index(agent)
        return self._view(self._slot, i, self._pos[i])

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        """``focal``'s task view with only ``other`` on the "others" layer, shape (27, 9, 7)."""
        i = self._live_index(focal, "focal agent")
        j = self._live_index(other, "other agent")
        if i == j:
            raise ValueError(
                f"the interaction view pairs two different agents, got {focal!r} twice"
            )
        return self._view(self._slot, i, self._pos[i], (j,))

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task views at its last 3 steps, oldest first: shape (3, 27, 9, 7)."""
        i = self._live_index(agent)
        out = np.empty((GI_HISTORY, *OBS_SHAPE), dtype=np.float32)
        for k in range(GI_HISTORY):
            slot = (self._slot - GI_HISTORY + 1 + k) % GI_HISTORY
            out[k] = self._view(slot, i, self._hist_pos[slot][i])
        return out

    def layout(self) -> dict[str, Any]:
        """The live agents' positions and held items, and the items on counters and boards.

        ``reset(options={"positions": layout["agents"], "items": layout["items"]})`` rebuilds it.
        """
        return {
            "agents": {self.possible_agents[i]: _xy(self._pos[i]) for i in self._live},
            "holding": {
                self.possible_agents[i]: None if self._hand[i] is None else item_name(self._hand[i])  # type: ignore[arg-type]
                for i in self._live
            },
            "items": [
                (item_name(item), _xy(c))
                for c, item in enumerate(self._content)
                if item is not None
            ],
        }

    # ---------------------------------------------------------------- rendering

    def render(self) -> np.ndarray | str | None:
        """An RGB image (``rgb_array``: 32-px cells, (224, 288, 3) uint8) or text (``ansi``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self.render_mode == "ansi":
            return self._render_text()
        return self._render_rgb()

    def _items_by_cell(self) -> dict[int, Item]:
        cells: dict[int, Item] = {c: it for c, it in enumerate(self._content) if it is not None}
        for i in self._live:
            held = self._hand[i]
            if held is not None:
                cells[self._pos[i]] = held
        return cells

    def _render_text(self) -> str:
        """Each cell as ``<station><agent><item>``; see docs/env-cooking.md for the letters."""
        items = self._items_by_cell()
        agents = {self._pos[i]: str(i) for i in self._live}
        lines = []
        for y in range(HEIGHT):
            cells = []
            for x in range(WIDTH):
                c = _cell(x, y)
                item = items.get(c)
                text = "" if item is None else _item_letters(item)
                cells.append(f"{MAP_ROWS[y][x]}{agents.get(c, ' ')}{text:<3}")
            lines.append(" ".join(cells).rstrip())
        return "\n".join(lines) + "\n"

    def _render_rgb(self) -> np.ndarray:
        px = _CELL_PX
        img = _background().copy()
        items = self._items_by_cell()
        for i in self._live:
            x, y = _xy(self._pos[i])
            img[y * px + 2:(y + 1) * px - 2, x * px + 2:(x + 1) * px - 2] = _AGENT_COLOURS[i]
            img[y * px + 5:(y + 1) * px - 5, x * px + 5:(x + 1) * px - 5] = (
                _AGENT_COLOURS[i] // 2 + 127
            )
        for c, item in items.items():
            x, y = _xy(c)
            _draw_item(img[y * px:(y + 1) * px, x * px:(x + 1) * px], item)
        return img


# ------------------------------------------------------------------------------------------------
# Drawing tables and helpers (rendering only; no effect on the simulation).

_CELL_PX = 32
_STATION_COLOURS = {
    FLOOR: (232, 230, 222),
    COUNTER: (168, 120, 72),
    BOARD: (96, 70, 48),
    DISPENSER: (150, 170, 210),
    DELIVERY: (245, 200, 30),
}
_INGREDIENT_COLOURS = np.array(
    [
        (90, 190, 60),    # lettuce
        (190, 150, 210),  # onion
        (210, 30, 40),    # apple
        (20, 100, 40),    # cucumber
        (215, 165, 95),   # bread
        (250, 90, 60),    # tomato
        (250, 230, 60),   # banana
        (255, 120, 160),  # watermelon
        (120, 30, 30),    # pepper
        (245, 135, 20),   # carrot
    ],
    dtype=np.uint8,
)
_AGENT_COLOURS = np.array([(40, 80, 220), (220, 40, 40), (30, 150, 60), (140, 50, 170)], np.uint8)
_LETTERS = "loaubtnwec"
"""One letter per ingredient (lower case fresh, upper case chopped) in the text rendering."""
_BACKGROUND: list[np.ndarray] = []


def _item_letters(item: Item) -> str:
    if isinstance(item, Plate):
        return "@" + "".join(_LETTERS[t].upper() for t in sorted(item.contents))
    if item >= N_INGREDIENTS:
        return _LETTERS[item - N_INGREDIENTS].upper()
    return _LETTERS[item]


def _background() -> np.ndarray:
    if not _BACKGROUND:
        px = _CELL_PX
        img = np.zeros((HEIGHT * px, WIDTH * px, 3), dtype=np.uint8)
        for c, station in enumerate(STATION):
            x, y = _xy(c)
            tile = img[y * px:(y + 1) * px, x * px:(x + 1) * px]
            tile[:] = _STATION_COLOURS[station]
            tile[0, :] = tile[:, 0] = 200 if station == FLOOR else 60
            if station == BOARD:
                tile[6:-6, 6:-6] = (205, 170, 120)
            elif station == DISPENSER:
                for k in range(3):
                    tile[8 + 6 * k:11 + 6 * k, 6:-6] = 250
            elif station == DELIVERY:
                tile[px // 2 - 2:px // 2 + 2, 5:-5] = tile[5:-5, px // 2 - 2:px // 2 + 2] = 255
        _BACKGROUND.append(img)
    return _BACKGROUND[0]


def _draw_item(tile: np.ndarray, item: Item) -> None:
    """Fresh ingredients as a square, chopped ones as four small squares, plates as a white dish."""
    if isinstance(item, Plate):
        tile[7:-7, 7:-7] = 250
        tile[7, 7:-7] = tile[-8, 7:-7] = tile[7:-7, 7] = tile[7:-7, -8] = 120
        for k, t in enumerate(item.contents):
            tile[12:20, 10 + 7 * k:16 + 7 * k] = _INGREDIENT_COLOURS[t]
        return
    if item >= N_INGREDIENTS:
        colour = _INGREDIENT_COLOURS[item - N_INGREDIENTS]
        for y0 in (9, 17):
            for x0 in (9, 17):
                tile[y0:y0 + 6, x0:x0 + 6] = colour
        return
    tile[9:-9, 9:-9] = _INGREDIENT_COLOURS[item]
