"""A small search-and-rescue world of ``cogrid`` (PyPI ``cogrid`` 0.3.2) as a coexist environment.

The world — its grid, the objects on it, moves, collisions, picking up and dropping — is cogrid's
``CoGridEnv`` in cogrid's ``search_rescue`` scope (its rubble, medkit and victim objects), on a 7 × 7
layout of our own (a 5 × 5 floor inside walls)::

    #######
    #G   M#      G green victim    M medkit
    #     #
    #     #
    #X    #      X rubble
    #PX  Y#      P purple victim (walled in by rubble)    Y yellow victim
    #######

cogrid 0.3.2 ships these objects but no rules for them, so the wrapper adds one through cogrid's
own interaction hook (``config["interactions"]``): **toggle** clears what the agent faces — a
rubble cell, or a victim, who is then rescued; the yellow victim only when the agent holds the
medkit. cogrid's own pick-up and drop branches handle the medkit.

Goals (one per agent): which victim the agent must see rescued — ``green_victim``,
``yellow_victim``, ``purple_victim``. A victim counts as rescued whoever rescues it, so agents help
one another by rescuing another's victim, by clearing the rubble in front of the purple one, or by
fetching the medkit. Agent ``i``'s reward each step: ``−step_penalty``, plus ``rescue_reward`` when
its victim is rescued (then it terminates and leaves the floor, dropping what it holds), plus
``subgoal_reward`` once an episode when its goal's sub-goal first holds (purple: a rubble cell next
to the purple victim is cleared, by anyone; yellow: the agent itself holds the medkit).

Actions (``Discrete(7)``, action 0 leaves the world as it is, as coexist's neutral action must):
``0`` stay, ``1`` up, ``2`` down, ``3`` left, ``4`` right, ``5`` pick up / drop, ``6`` toggle. A
move turns the agent to face its direction even when the cell is blocked (cogrid's rule), so
"move towards the victim, then toggle" rescues it.

Views, all float32 and flat: the task view is 7 layers over the 5 × 5 floor (own position, the
other agents, the medkit on the floor, rubble, and the three victims) followed by the agent's
facing direction (4, one-hot), "I hold the medkit" and "another agent holds the medkit": 181 floats.
The interaction view is the focal agent's task view with only the paired agent in the "others"
layer and flag. The goal-inference view stacks an agent's last 3 task views, oldest first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from cogrid.cogrid_env import CoGridEnv
from cogrid.core.actions import Actions
from cogrid.core.objects import object_to_idx
from cogrid.core.pipeline.context import clear_facing_cell
from cogrid.core.pipeline.interactions import branch_drop_on_empty, branch_pickup
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from coexist_cogrid import ENV_NAME
from trainer.envs.base import (
    GI_HISTORY,
    CoexistEnvMixin,
    EnvSpec,
    check_int_option,
    check_number_option,
    construct,
)

SCOPE = "search_rescue"
"""cogrid's object scope whose rubble, medkit and victims the world is made of."""

LAYOUT: tuple[str, ...] = (
    "#######",
    "#G   M#",
    "#     #",
    "#     #",
    "#X    #",
    "#PX  Y#",
    "#######",
)
HEIGHT, WIDTH = len(LAYOUT), len(LAYOUT[0])
FLOOR_H, FLOOR_W = HEIGHT - 2, WIDTH - 2
FLOOR_CELLS = FLOOR_H * FLOOR_W

GOALS: tuple[str, ...] = ("green_victim", "yellow_victim", "purple_victim")
"""The goals in their fixed order: which victim the agent must see rescued (cogrid object ids)."""

ACTIONS: tuple[str, ...] = ("stay", "up", "down", "left", "right", "pick_up_or_drop", "toggle")
_COGRID_ACTION = (
    Actions.Noop,
    Actions.MoveUp,
    Actions.MoveDown,
    Actions.MoveLeft,
    Actions.MoveRight,
    Actions.PickupDrop,
    Actions.Toggle,
)
TOGGLE = ACTIONS.index("toggle")

LAYERS: tuple[str, ...] = ("own_position", "others_positions", "medkit", "rubble", *GOALS)
SCALARS: tuple[str, ...] = (
    "facing_right", "facing_down", "facing_left", "facing_up",  # cogrid's direction order
    "holds_medkit", "other_holds_medkit",
)
VIEW_SIZE = len(LAYERS) * FLOOR_CELLS + len(SCALARS)

MAX_AGENTS = 4
"""cogrid resolves collisions exactly for up to 4 agents; 4 also leaves the floor roomy."""

_DIR_VEC = ((0, 1), (1, 0), (0, -1), (-1, 0))  # cogrid's Right, Down, Left, Up as (d_row, d_col)
_PARKING = ((0, 0), (0, WIDTH - 1), (HEIGHT - 1, 0), (HEIGHT - 1, WIDTH - 1))
"""Wall corners where agents that finished wait: no floor cell is next to one."""

RENDER_MODES = ("ansi", "rgb_array")
_CHAR = {"green_victim": "G", "yellow_victim": "Y", "purple_victim": "P", "medkit": "M", "rubble": "X"}
_COLOUR = {
    "wall": (110, 110, 110), "floor": (235, 235, 225), "rubble": (140, 90, 50),
    "medkit": (230, 40, 40), "green_victim": (40, 170, 60), "yellow_victim": (235, 200, 30),
    "purple_victim": (140, 60, 180),
}
_AGENT_COLOURS = ((31, 119, 180), (255, 127, 14), (23, 190, 207), (227, 119, 194))


def env(**options: Any) -> RescueEnv:
    """Build the ``cogrid_rescue`` environment; unknown option names are a ``ValueError``."""
    result: RescueEnv = construct(RescueEnv, ENV_NAME, options)
    return result


def _layout_fn(**_: Any) -> tuple[str, list[str], np.ndarray]:
    """cogrid's ``grid.layout_fn``: our layout, without touching cogrid's global layout registry."""
    return f"{ENV_NAME}_v0", list(LAYOUT), np.zeros((HEIGHT, WIDTH), dtype=np.int32)


class _ToggleClears:
    """A cogrid interaction branch: toggling clears the faced rubble or rescues the faced victim
    (the yellow one only for an agent holding the medkit)."""

    def __init__(self, ids: dict[str, int]) -> None:
        self.rubble, self.medkit = ids["rubble"], ids["medkit"]
        self.green, self.yellow, self.purple = (ids[g] for g in GOALS)

    def __call__(self, ctx: Any) -> tuple[Any, dict[str, Any]]:
        facing = ctx.facing_type
        clears = (
            (facing == self.rubble)
            | (facing == self.green)
            | (facing == self.purple)
            | ((facing == self.yellow) & (ctx.held_item == self.medkit))
        )
        should_apply = ctx.can_interact & (ctx.action == ctx.action_id.toggle) & clears
        return should_apply, {"object_type_map": clear_facing_cell(ctx)}


class RescueEnv(ParallelEnv, CoexistEnvMixin):
    """cogrid's search-and-rescue world as a PettingZoo ParallelEnv; see the module docstring."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": f"{ENV_NAME}_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 5,
        "is_parallelizable": True,
    }
    goals = GOALS

    def __init__(
        self,
        *,
        n_agents: int = 2,
        goals: Sequence[str] | None = None,
        max_steps: int = 50,
        step_penalty: float = 0.01,
        rescue_reward: float = 1.0,
        subgoal_reward: float = 0.25,
        render_mode: str | None = None,
        cell_pixels: int = 32,
    ) -> None:
        """Options: ``n_agents`` 1–4, ``goals`` (one per agent; else drawn each reset), the
        episode length and the reward's three terms; ``render_mode`` ``ansi`` or ``rgb_array``."""
        check_int_option("n_agents", n_agents, 1, MAX_AGENTS)
        check_int_option("max_steps", max_steps, 1, 10**6)
        check_int_option("cell_pixels", cell_pixels, 4, 256)
        check_number_option("step_penalty", step_penalty, 0.0)
        check_number_option("rescue_reward", rescue_reward, 0.0)
        check_number_option("subgoal_reward", subgoal_reward, 0.0)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; supported: {', '.join(RENDER_MODES)} or None"
            )
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._fixed_goals = None if goals is None else self._goal_indices(goals, "goals")
        self.max_steps = max_steps
        self.step_penalty = float(step_penalty)
        self.rescue_reward = float(rescue_reward)
        self.subgoal_reward = float(subgoal_reward)
        self.render_mode = render_mode
        self.cell_pixels = cell_pixels

        self._ids = {name: object_to_idx(name, scope=SCOPE) for name in ("rubble", "medkit", *GOALS)}
        self._cogrid = CoGridEnv(
            config={
                "name": ENV_NAME,
                "num_agents": n_agents,
                "action_set": "cardinal_actions",
                # cogrid computes an observation of its own every step; the cheapest is asked for
                # and never read: the views are built here from cogrid's state.
                "features": ["agent_position"],
                "rewards": [],
                "grid": {"layout_fn": _layout_fn},
                "max_steps": max_steps,
                "scope": SCOPE,
                "interactions": [branch_pickup, branch_drop_on_empty, _ToggleClears(self._ids)],
            }
        )
        cogrid_actions = self._cogrid.action_set
        self._to_cogrid = tuple(cogrid_actions.index(a) for a in _COGRID_ACTION)

        self._victim_cell = {g: _find(g) for g in GOALS}
        self._purple_rubble = tuple(
            (r, c)
            for r, c in _neighbours(*self._victim_cell["purple_victim"])
            if LAYOUT[r][c] == _CHAR["rubble"]
        )
        self._free_cells = tuple(
            (r, c) for r in range(1, HEIGHT - 1) for c in range(1, WIDTH - 1) if LAYOUT[r][c] == " "
        )

        self._observation_spaces = {
            a: spaces.Box(0.0, 1.0, (VIEW_SIZE,), dtype=np.float32) for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(len(ACTIONS)) for a in self.possible_agents}

        n = n_agents
        self.np_random: np.random.Generator | None = None
        self._goal_idx = np.zeros(n, dtype=np.int64)
        self._present = [True] * n
        self._rescued = dict.fromkeys(GOALS, False)
        self._rescued_by: dict[str, str | None] = dict.fromkeys(GOALS)
        self._subgoal = [False] * n
        self._steps = 0
        self._history: list[np.ndarray] = []
        self._seen: tuple[dict[int, int], frozenset[int]] = ({}, frozenset())
        """Where the agents on the floor stood (floor cell index) and who held the medkit, as the
        newest task views saw it."""
        self._started = False

    # ----------------------------------------------------------------- spaces and spec

    def observation_space(self, agent: str) -> spaces.Box:
        """The task view's space: 181 floats in [0, 1] (the same object on every call)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """Discrete(7): 0 stay, 1 up, 2 down, 3 left, 4 right, 5 pick up / drop, 6 toggle."""
        return self._action_spaces[agent]

    def options(self) -> dict[str, Any]:
        """The environment-defining options (JSON-able; no render or goal settings)."""
        return {
            "n_agents": len(self.possible_agents),
            "max_steps": self.max_steps,
            "step_penalty": self.step_penalty,
            "rescue_reward": self.rescue_reward,
            "subgoal_reward": self.subgoal_reward,
        }

    def spec(self) -> EnvSpec:
        """Views: task and interaction (181,), goal inference (3, 181); 7 actions, 3 goals."""
        return EnvSpec(
            name=ENV_NAME,
            observation_shapes={
                "task": (VIEW_SIZE,),
                "interaction": (VIEW_SIZE,),
                "goal_inference": (GI_HISTORY, VIEW_SIZE),
            },
            action_count=len(ACTIONS),
            goals=GOALS,
            options=self.options(),
            max_agents=MAX_AGENTS,
        )

    # ----------------------------------------------------------------- episode

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode: agents on random free cells facing random ways.

        ``options={"goals": [...]}`` sets this episode's goals (one per agent); other option keys
        are ignored. Everything random is drawn from the generator ``seed`` seeds (cogrid's own
        generator, which orders simultaneous moves, is seeded from it).
        """
        if seed is not None or self.np_random is None:
            self.np_random, _ = seeding.np_random(seed)
        rng = self.np_random
        n = len(self.possible_agents)
        # Drawn even when given, so that a seed places the agents the same way whatever the goals.
        drawn = rng.integers(len(GOALS), size=n)
        requested = (options or {}).get("goals")
        if requested is not None:
            self._goal_idx = self._goal_indices(requested, "reset option goals")
        elif self._fixed_goals is not None:
            self._goal_idx = self._fixed_goals.copy()
        else:
            self._goal_idx = drawn
        self._cogrid.reset(seed=int(rng.integers(2**31 - 1)))
        cells = rng.choice(len(self._free_cells), size=n, replace=False)
        positions = np.array([self._free_cells[k] for k in cells], dtype=np.int32)
        directions = rng.integers(4, size=n).astype(np.int32)
        self._replace_state(agent_pos=positions, agent_dir=directions)

        self._present = [True] * n
        self._rescued = dict.fromkeys(GOALS, False)
        self._rescued_by = dict.fromkeys(GOALS)
        self._subgoal = [False] * n
        self._steps = 0
        self.agents = self.possible_agents[:]
        self._started = True
        obs = self._observe()
        self._history = [obs] * GI_HISTORY
        infos = {a: self._info(i, ()) for i, a in enumerate(self.agents)}
        return {a: obs[i] for i, a in enumerate(self.agents)}, infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Advance one step; every live agent needs an action in 0 … 6."""
        if not self.agents:
            raise RuntimeError("the episode is over (or has not started): call reset() first")
        chosen = self._action_indices(actions)
        noop = self._to_cogrid[0]
        joint = {i: noop for i in range(len(self.possible_agents))}  # finished agents stay put
        for i, a in chosen.items():
            joint[i] = self._to_cogrid[a]
        self._cogrid.step(joint)  # cogrid's rewards and done flags are not used: see below
        self._steps += 1

        state = self._state()
        grid = np.asarray(state.object_type_map)
        pos = np.asarray(state.agent_pos)
        facing = [(int(r) + _DIR_VEC[d][0], int(c) + _DIR_VEC[d][1])
                  for (r, c), d in zip(pos.tolist(), np.asarray(state.agent_dir).tolist(), strict=True)]
        rescued_now = []
        for goal, cell in self._victim_cell.items():
            if not self._rescued[goal] and grid[cell] != self._ids[goal]:
                self._rescued[goal] = True
                rescued_now.append(goal)
                # Whoever toggled facing the victim; agents act in index order, the first wins.
                by = [i for i, a in chosen.items() if a == TOGGLE and facing[i] == cell]
                self._rescued_by[goal] = self.possible_agents[min(by)] if by else None
        purple_open = any(grid[c] != self._ids["rubble"] for c in self._purple_rubble)
        held = np.asarray(state.agent_inv)[:, 0]

        live = self.agents
        truncate = self._steps >= self.max_steps
        rewards: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        finished: list[int] = []
        for agent in live:
            i = self._index[agent]
            goal = GOALS[int(self._goal_idx[i])]
            reward = -self.step_penalty
            subgoal = (goal == "purple_victim" and purple_open) or (
                goal == "yellow_victim" and held[i] == self._ids["medkit"]
            )
            if subgoal and not self._subgoal[i]:  # paid once an episode
                self._subgoal[i] = True
                reward += self.subgoal_reward
            done = self._rescued[goal]
            if done:
                reward += self.rescue_reward
                finished.append(i)
            rewards[agent] = reward
            terminations[agent] = done
            truncations[agent] = truncate and not done

        # The views are taken before finished agents leave: their last view shows where they ended.
        obs = self._observe()
        self._history = [*self._history[1:], obs]
        infos = {a: self._info(self._index[a], tuple(rescued_now)) for a in live}
        observations = {a: obs[self._index[a]] for a in live}
        if finished:
            self._leave(finished)
        self.agents = [] if truncate else [a for a in live if not terminations[a]]
        return observations, rewards, terminations, truncations, infos

    # ----------------------------------------------------------------- the three views

    def task_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view (181,): 7 floor layers, facing (4), medkit flags (2)."""
        self._require_started()
        return self._history[-1][self._agent_index(agent)].copy()

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        """``focal``'s task view with only ``other`` in the others layer and medkit flag, (181,).

        An agent that has finished is absent from the floor, so it is absent from the view too.
        """
        self._require_started()
        f, o = self._agent_index(focal), self._agent_index(other)
        if f == o:
            raise ValueError(f"interaction view needs two different agents, got {focal!r} twice")
        view = self._history[-1][f].copy()
        others = view[FLOOR_CELLS : 2 * FLOOR_CELLS]
        others[:] = 0.0
        cells, holders = self._seen  # the floor as the newest task views saw it
        if o in cells:
            others[cells[o]] = 1.0
        view[-1] = float(o in holders)
        return view

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view over its last 3 steps, oldest first, (3, 181)."""
        self._require_started()
        i = self._agent_index(agent)
        return np.stack([obs[i] for obs in self._history])

    # ----------------------------------------------------------------- state access

    @property
    def cogrid(self) -> CoGridEnv:
        """The wrapped cogrid env (read its state; do not step it directly)."""
        return self._cogrid

    def agent_goal(self, agent: str) -> str:
        """The goal of ``agent`` in the current episode."""
        self._require_started()
        return GOALS[int(self._goal_idx[self._agent_index(agent)])]

    def rescued(self) -> dict[str, bool]:
        """Which victims have been rescued this episode."""
        return dict(self._rescued)

    def positions(self) -> dict[str, tuple[int, int] | None]:
        """Each agent's (row, col) on the 7 × 7 grid, None once it has left the floor."""
        pos = np.asarray(self._state().agent_pos).tolist()
        return {a: ((int(pos[i][0]), int(pos[i][1])) if self._present[i] else None)
                for i, a in enumerate(self.possible_agents)}

    def place_agents(
        self, positions: Sequence[tuple[int, int]], directions: Sequence[int] | None = None
    ) -> dict[str, np.ndarray]:
        """Put the live agents on given free cells (tests, scripted scenarios), facing
        ``directions`` (0 right, 1 down, 2 left, 3 up); returns every agent's new task view."""
        self._require_started()
        n = len(self.possible_agents)
        state = self._state()
        grid = np.asarray(state.object_type_map)
        if len(positions) != n or (directions is not None and len(directions) != n):
            raise ValueError(f"need one position (and direction) per agent ({n})")
        cells = [(int(r), int(c)) for r, c in positions]
        live = [i for i in range(n) if self._present[i]]
        if len({cells[i] for i in live}) != len(live) or any(
            not (0 < r < HEIGHT - 1 and 0 < c < WIDTH - 1) or grid[r, c] != 0
            for r, c in (cells[i] for i in live)
        ):
            raise ValueError(f"positions must be distinct empty floor cells, got {cells}")
        pos = np.asarray(state.agent_pos).copy()
        dirs = np.asarray(state.agent_dir).copy()
        for i in live:
            pos[i] = cells[i]
            if directions is not None:
                check_int_option("direction", directions[i], 0, 3)
                dirs[i] = directions[i]
        self._replace_state(agent_pos=pos.astype(np.int32), agent_dir=dirs.astype(np.int32))
        obs = self._observe()
        self._history = [*self._history[1:], obs]
        return {a: obs[i].copy() for i, a in enumerate(self.possible_agents)}

    # ----------------------------------------------------------------- rendering

    def render(self) -> np.ndarray | str | None:
        """A text grid for ``ansi``; an RGB frame (H, W, 3) uint8 for ``rgb_array``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; nothing to draw")
            return None
        self._require_started()
        return self._render_text() if self.render_mode == "ansi" else self._render_rgb()

    def _cell_names(self) -> list[list[str]]:
        names = {v: k for k, v in self._ids.items()}
        grid = np.asarray(self._state().object_type_map)
        return [
            ["wall" if LAYOUT[r][c] == "#" else names.get(int(grid[r, c]), "floor") for c in range(WIDTH)]
            for r in range(HEIGHT)
        ]

    def _render_text(self) -> str:
        cells = self._cell_names()
        rows = [["#" if n == "wall" else _CHAR.get(n, ".") for n in row] for row in cells]
        for agent, p in self.positions().items():
            if p is not None:
                rows[p[0]][p[1]] = agent.rsplit("_", 1)[1]
        lines = [f"step {self._steps}/{self.max_steps}"]
        lines += ["".join(row) for row in rows]
        for i, agent in enumerate(self.possible_agents):
            goal = GOALS[int(self._goal_idx[i])]
            state = "done" if self._rescued[goal] else "holding medkit" if self._holds_medkit(i) else ""
            lines.append(f"{i}: {agent} → {goal} {state}".rstrip())
        lines.append("G/Y/P victims, X rubble, M medkit, digits agents")
        return "\n".join(lines)

    def _render_rgb(self) -> np.ndarray:
        px = self.cell_pixels
        image = np.zeros((HEIGHT * px, WIDTH * px, 3), dtype=np.uint8)
        pad = max(1, px // 8)
        for r, row in enumerate(self._cell_names()):
            for c, name in enumerate(row):
                tile = image[r * px : (r + 1) * px, c * px : (c + 1) * px]
                tile[:] = _COLOUR["wall" if name == "wall" else "floor"]
                if name not in ("wall", "floor"):
                    tile[pad:-pad, pad:-pad] = _COLOUR[name]
        yy, xx = np.mgrid[0:px, 0:px]
        disc = (yy - px / 2 + 0.5) ** 2 + (xx - px / 2 + 0.5) ** 2 <= (px / 2 - pad) ** 2
        for i, p in enumerate(self.positions().values()):
            if p is not None:
                tile = image[p[0] * px : (p[0] + 1) * px, p[1] * px : (p[1] + 1) * px]
                tile[disc] = _AGENT_COLOURS[i % len(_AGENT_COLOURS)]
                if self._holds_medkit(i):
                    tile[px // 2 - pad : px // 2 + pad, px // 2 - pad : px // 2 + pad] = _COLOUR["medkit"]
        return image

    def close(self) -> None:
        """Nothing to release (cogrid's renderer is never opened)."""

    # ----------------------------------------------------------------- internals

    def _state(self) -> Any:
        """cogrid's current ``EnvState`` (cogrid 0.3.2 keeps it in ``_env_state``)."""
        return self._cogrid._env_state

    def _replace_state(self, **fields: Any) -> None:
        self._cogrid._env_state = dataclasses.replace(self._state(), **fields)

    def _holds_medkit(self, i: int) -> bool:
        return self._present[i] and int(np.asarray(self._state().agent_inv)[i, 0]) == self._ids["medkit"]

    def _leave(self, finished: list[int]) -> None:
        """Finished agents leave the floor: what they hold is left where they stood."""
        state = self._state()
        pos = np.asarray(state.agent_pos).copy()
        inv = np.asarray(state.agent_inv).copy()
        grid = np.asarray(state.object_type_map).copy()
        for i in finished:
            r, c = (int(x) for x in pos[i])
            if inv[i, 0] != -1:
                grid[r, c] = inv[i, 0]
                inv[i, 0] = -1
            pos[i] = _PARKING[i]
            self._present[i] = False
        self._replace_state(agent_pos=pos, agent_inv=inv, object_type_map=grid)

    def _observe(self) -> np.ndarray:
        """Task views of all agents, (n, 181) float32."""
        state = self._state()
        floor = np.asarray(state.object_type_map)[1:-1, 1:-1]
        pos = np.asarray(state.agent_pos).tolist()
        dirs = np.asarray(state.agent_dir).tolist()
        held = np.asarray(state.agent_inv)[:, 0].tolist()
        medkit = self._ids["medkit"]
        n = len(self.possible_agents)

        frame = np.zeros(VIEW_SIZE, dtype=np.float32)
        layers = frame[: len(LAYERS) * FLOOR_CELLS].reshape(len(LAYERS), FLOOR_CELLS)
        flat = floor.reshape(-1)
        layers[2] = flat == medkit
        layers[3] = flat == self._ids["rubble"]
        for k, goal in enumerate(GOALS):
            layers[4 + k] = flat == self._ids[goal]
        present = [i for i in range(n) if self._present[i]]
        cell = {i: (pos[i][0] - 1) * FLOOR_W + (pos[i][1] - 1) for i in present}
        for i in present:
            layers[1, cell[i]] = 1.0
        holders = [i for i in present if held[i] == medkit]
        self._seen = (cell, frozenset(holders))

        obs = np.empty((n, VIEW_SIZE), dtype=np.float32)
        obs[:] = frame
        scalars = len(LAYERS) * FLOOR_CELLS
        for i in range(n):
            if i in cell:
                obs[i, cell[i]] = 1.0  # own position
                obs[i, FLOOR_CELLS + cell[i]] = 0.0  # not among the others
                obs[i, scalars + dirs[i]] = 1.0
            obs[i, scalars + 4] = float(i in holders)
            obs[i, scalars + 5] = float(any(j != i for j in holders))
        return obs

    def _info(self, i: int, rescued_now: tuple[str, ...]) -> dict[str, Any]:
        goal = GOALS[int(self._goal_idx[i])]
        return {
            "goal": goal,
            "completed": self._rescued[goal],
            "rescued_by": self._rescued_by[goal],
            "rescued_now": list(rescued_now),
            "subgoals_done": int(self._subgoal[i]),
            "holds_medkit": self._holds_medkit(i),
        }

    def _goal_indices(self, goals: Any, where: str) -> np.ndarray:
        n = len(self.possible_agents)
        if isinstance(goals, str) or not isinstance(goals, Sequence) or len(goals) != n:
            raise ValueError(f"{where} must list one goal per agent ({n}), got {goals!r}")
        out = []
        for g in goals:
            if g not in GOALS:
                raise ValueError(f"unknown {ENV_NAME} goal {g!r}; goals: {', '.join(GOALS)}")
            out.append(GOALS.index(g))
        return np.array(out, dtype=np.int64)

    def _action_indices(self, actions: dict[str, Any]) -> dict[int, int]:
        unknown = [a for a in actions if a not in self.agents]
        missing = [a for a in self.agents if a not in actions]
        if unknown or missing:
            raise ValueError(
                f"actions must cover exactly the live agents {self.agents}; "
                f"missing {missing}, extra {unknown}"
            )
        out = {}
        for agent in self.agents:
            action = actions[agent]
            if isinstance(action, np.ndarray) and action.shape == ():
                action = action.item()
            if (
                isinstance(action, bool | np.bool_)
                or not isinstance(action, int | np.integer)
                or not 0 <= action < len(ACTIONS)
            ):
                raise ValueError(
                    f"invalid action {action!r} for {agent}: expected an int in 0…{len(ACTIONS) - 1}"
                )
            out[self._index[agent]] = int(action)
        return out

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}") from None

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError("call reset() first")


def _find(goal: str) -> tuple[int, int]:
    char = _CHAR[goal]
    return next((r, c) for r, row in enumerate(LAYOUT) for c, ch in enumerate(row) if ch == char)


def _neighbours(r: int, c: int) -> tuple[tuple[int, int], ...]:
    return ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
