"""Level-Based Foraging (PyPI ``lbforaging`` 2.0.0) as a PettingZoo ParallelEnv with grid views.

The game itself — spawning, moves, collisions, loading — is lbforaging's ``ForagingEnv``; this
wrapper adds what the framework needs and works around three traps of 2.0.0:

- ``grid_observation=True`` crashes in its constructor, so the 4-layer grid views are built here
  from the env's ``field`` and ``players``;
- at the step limit it reports ``terminated=True`` and never ``truncated``: here running out of
  steps is a *truncation*, and only an empty field (all food loaded) is a *termination*;
- its rewards are normalised over all food of the episode: here an agent's reward is, by default,
  the food it loads in food-level units (its level-weighted share of each food it helps load),
  minus a step penalty.

One goal, ``collect_food``: LBF is cooperative, every agent wants the field cleared. The interaction
reward — the food the *other* agents load — is in ``info[agent]["food_others"]``. Full reference:
``docs/env-foraging.md``.

One module for one environment (its wrapper, views, rewards and food-level rule), so the whole of
what coexist changes about lbforaging is read in one place.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from lbforaging.foraging.environment import ForagingEnv as _LbfEnv
from numpy.typing import ArrayLike
from pettingzoo import ParallelEnv

from trainer.envs.base import (
    GI_HISTORY,
    CoexistEnvMixin,
    EnvSpec,
    check_int_option,
    check_number_option,
    construct,
)

GOALS: tuple[str, ...] = ("collect_food",)

ACTIONS = ("none", "north", "south", "west", "east", "load")
"""lbforaging's own action numbering (``Action`` enum 0 … 5)."""

MAX_AGENTS = 5

RENDER_MODES = ("rgb_array", "ansi")

FOOD_LEVELS = ("fixed", "team")
"""How a food's level is drawn: ``fixed``, lbforaging 2.0.0's, in ``min_food_level`` …
``max_food_level`` whatever the agents' levels; ``team``, the rule of the paper's own lbforaging
fork (DavidRother/lb-foraging, ``spawn_food(max_level=sum(player_levels[:3]))`` with numpy's
exclusive upper bound), in ``min_food_level`` … min(``max_food_level``, S − 1), S the summed
level of the three lowest-level agents, so a lone agent can load every food and a pair of level-2
agents meets food only both together can load."""

LAYERS = ("own_level", "food_levels", "others_levels", "free_cells")

_AGENT_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14))
_AGENT_LETTERS = "ABCDE"


def env(**options: Any) -> ForagingEnv:
    """Build the foraging environment; unknown option names are a ``ValueError``."""
    result: ForagingEnv = construct(ForagingEnv, "foraging", options)
    return result


class ForagingEnv(ParallelEnv, CoexistEnvMixin):
    """lbforaging wrapped as a PettingZoo ParallelEnv; see the module docstring and the docs."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "foraging_v0",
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
        max_steps: int = 400,
        field_size: int = 8,
        food_count: int = 4,
        min_food_level: int = 1,
        max_food_level: int = 3,
        min_player_level: int = 1,
        max_player_level: int = 2,
        force_coop: bool = False,
        food_levels: str = "fixed",
        step_penalty: float = 0.0025,
        load_penalty: float = 0.0,
        normalize_reward: bool = False,
        lbf_flat_observation: bool = False,
        render_mode: str | None = None,
        cell_pixels: int = 40,
    ) -> None:
        """Options and defaults as documented in ``docs/env-foraging.md``."""
        check_int_option("n_agents", n_agents, 1, MAX_AGENTS)
        check_int_option("max_steps", max_steps, 1, 10**9)
        # lbforaging spawns food away from the border, so smaller fields leave no room.
        check_int_option("field_size", field_size, 5, 32)
        check_int_option("food_count", food_count, 1, 32)
        check_int_option("min_food_level", min_food_level, 1, 99)
        check_int_option("max_food_level", max_food_level, min_food_level, 99)
        check_int_option("min_player_level", min_player_level, 1, 99)
        check_int_option("max_player_level", max_player_level, min_player_level, 99)
        check_int_option("cell_pixels", cell_pixels, 8, 256)
        if food_levels not in FOOD_LEVELS:
            raise ValueError(f"option 'food_levels' must be one of {', '.join(FOOD_LEVELS)}, "
                             f"got {food_levels!r}")
        _check_nonneg("step_penalty", step_penalty)
        _check_nonneg("load_penalty", load_penalty)
        for name, flag in (
            ("force_coop", force_coop),
            ("normalize_reward", normalize_reward),
            ("lbf_flat_observation", lbf_flat_observation),
        ):
            if not isinstance(flag, bool):
                raise ValueError(f"option {name!r} must be true or false, got {flag!r}")
        if goals is not None:
            if isinstance(goals, str) or not isinstance(goals, Sequence) or len(goals) != n_agents:
                raise ValueError(f"goals must list one goal per agent ({n_agents}), got {goals!r}")
            for g in goals:
                _check_goal(g)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; supported: {', '.join(RENDER_MODES)} or None"
            )
        self._lbf = _LbfEnv(
            players=n_agents,
            min_player_level=min_player_level,
            max_player_level=max_player_level,
            min_food_level=min_food_level,
            max_food_level=max_food_level,
            field_size=(field_size, field_size),
            max_num_food=food_count,
            sight=field_size,
            max_episode_steps=max_steps,
            force_coop=force_coop,
            normalize_reward=True,  # undone below, exactly, with the episode's food total
            grid_observation=False,  # True crashes in 2.0.0's constructor
            penalty=load_penalty,
        )
        if not lbf_flat_observation:
            # lbforaging builds (and space-checks) a flat vector observation per player on every
            # reset and step: half its step time, and the wrapper never reads it. The method is
            # pure (no state changes), so skipping it leaves the game itself untouched.
            setattr(self._lbf, "_make_gym_obs", _no_flat_observation)  # noqa: B010
        self.lbf_flat_observation = lbf_flat_observation
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.max_steps = max_steps
        self.field_size = field_size
        self.food_count = food_count
        self.min_food_level, self.max_food_level = min_food_level, max_food_level
        self.min_player_level, self.max_player_level = min_player_level, max_player_level
        self.force_coop = force_coop
        self.food_levels = food_levels
        self.step_penalty = float(step_penalty)
        self.load_penalty = float(load_penalty)
        self.normalize_reward = normalize_reward
        self.render_mode = render_mode
        self.cell_pixels = cell_pixels

        shape = (len(LAYERS), field_size, field_size)
        high = float(max(max_food_level, max_player_level))
        self._observation_spaces = {
            a: spaces.Box(0.0, high, shape, dtype=np.float32) for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(len(ACTIONS)) for a in self.possible_agents}
        n = n_agents
        self._food_total = 0
        self._food_collected = [0.0] * n
        self._food_others_collected = [0.0] * n
        self._steps = 0
        self._history: list[np.ndarray] = []
        self._started = False

    # ----------------------------------------------------------------- spaces and spec

    def observation_space(self, agent: str) -> spaces.Box:
        """The task view's space (the same object on every call)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """Discrete(6): 0 none, 1 north, 2 south, 3 west, 4 east, 5 load."""
        return self._action_spaces[agent]

    def options(self) -> dict[str, Any]:
        """The environment-defining options (JSON-able; no render settings). ``food_levels`` only
        when not lbforaging's ``fixed``: stores that declared foraging before it existed match."""
        options: dict[str, Any] = {
            "n_agents": len(self.possible_agents),
            "max_steps": self.max_steps,
            "field_size": self.field_size,
            "food_count": self.food_count,
            "min_food_level": self.min_food_level,
            "max_food_level": self.max_food_level,
            "min_player_level": self.min_player_level,
            "max_player_level": self.max_player_level,
            "force_coop": self.force_coop,
            "step_penalty": self.step_penalty,
            "load_penalty": self.load_penalty,
            "normalize_reward": self.normalize_reward,
        }
        if self.food_levels != "fixed":
            options["food_levels"] = self.food_levels
        return options

    def spec(self) -> EnvSpec:
        """Views: task and interaction (4, F, F), goal inference (3, 4, F, F); 6 actions, 1 goal."""
        view = (len(LAYERS), self.field_size, self.field_size)
        return EnvSpec(
            name="foraging",
            observation_shapes={
                "task": view,
                "interaction": view,
                "goal_inference": (GI_HISTORY, *view),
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
        """Start an episode; the seed seeds lbforaging's RNG; ``options["goals"]`` is checked."""
        requested = (options or {}).get("goals")
        if requested is not None:
            if isinstance(requested, str) or len(requested) != len(self.possible_agents):
                raise ValueError(
                    f"reset option goals must list one goal per agent, got {requested!r}"
                )
            for g in requested:
                _check_goal(g)
        # lbforaging seeds its np_random only when given a seed; unseeded resets continue it.
        self._lbf.reset(seed=seed)
        if self.food_levels == "team":
            self._level_food_for_team()
        n = len(self.possible_agents)
        self._food_total = int(self._lbf.field.sum())
        self._food_collected = [0.0] * n
        self._food_others_collected = [0.0] * n
        self._steps = 0
        self.agents = self.possible_agents[:]
        self._started = True
        obs = self._observe()
        self._history = [obs] * GI_HISTORY
        infos = self._infos([0.0] * n, [0.0] * n, remaining=self._food_total)
        return dict(zip(self.agents, obs, strict=True)), infos

    def _level_food_for_team(self) -> None:
        """Redraw each spawned food's level by the ``team`` rule (``FOOD_LEVELS``), from
        lbforaging's own RNG so a seeded reset stays reproducible; positions are lbforaging's."""
        lbf = self._lbf
        lowest = sorted(int(p.level) for p in lbf.players)[:3]
        top = max(self.min_food_level, min(self.max_food_level, sum(lowest) - 1))
        rows, cols = np.nonzero(lbf.field)
        lbf.field[rows, cols] = lbf.np_random.integers(self.min_food_level, top + 1, size=len(rows))
        lbf._food_spawned = lbf.field.sum()  # lbforaging normalises its rewards by it

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Advance one step; each live agent needs an action in 0 … 5."""
        if not self.agents:
            raise RuntimeError("the episode is over (or has not started): call reset() first")
        joint = self._joint_action(actions)
        # lbforaging's flat observation is unused; its done flag is re-derived below.
        _, lbf_rewards, _, _, _ = self._lbf.step(joint)
        self._steps += 1
        # Plain floats: for at most five agents this beats numpy's per-call overhead.
        total, penalty = self._food_total, self.step_penalty
        # A failed load gives exactly -load_penalty and no food in the same step: the parts split.
        # Normalised reward = level·food / (Σ loaders' levels · food total): undo the last factor.
        food = [round(r * total, 9) if r > 0.0 else 0.0 for r in lbf_rewards]
        eaten = sum(food)
        food_others = [eaten - f for f in food]
        if self.normalize_reward:
            rewards = [r - penalty for r in lbf_rewards]
        else:
            rewards = [f + min(r, 0.0) - penalty for f, r in zip(food, lbf_rewards, strict=True)]
        if eaten:
            for i, (f, o) in enumerate(zip(food, food_others, strict=True)):
                self._food_collected[i] += f
                self._food_others_collected[i] += o

        remaining = int(self._lbf.field.sum())
        terminated = remaining == 0
        truncated = not terminated and self._steps >= self.max_steps
        obs = self._observe()
        self._history = [*self._history[1:], obs]
        agents = self.agents
        infos = self._infos(food, food_others, remaining=remaining)
        result = (
            dict(zip(agents, obs, strict=True)),
            dict(zip(agents, rewards, strict=True)),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            infos,
        )
        if terminated or truncated:
            self.agents = []
        return result

    # ----------------------------------------------------------------- the three views

    def task_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view, (4, F, F): own level, food levels, others' levels, free cells."""
        self._require_started()
        return self._history[-1][self._agent_index(agent)].copy()

    @property
    def coordinate_size(self) -> int:
        """Length of :meth:`coordinate_observation`: 3 + 3 · food_count."""
        return 3 + 3 * int(self.food_count)

    def coordinate_observation(self, agent: str) -> np.ndarray:
        """``agent``'s coordinates, (3 + 3 · food_count,): its own (row, col, level), then each
        food's (row, col, level) in row-major order of the food left, (-1, -1, 0) for each eaten
        one. The raw numbers GPL's authors give their type inference (``coordinate_views``)."""
        self._require_started()
        return coordinate_views(self._lbf, self.food_count)[self._agent_index(agent)]

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        """``focal``'s view with only ``other`` in the others layer and as obstacle, (4, F, F)."""
        self._require_started()
        f, o = self._agent_index(focal), self._agent_index(other)
        if f == o:
            raise ValueError(f"interaction view needs two different agents, got {focal!r} twice")
        field = self._lbf.field
        players = self._lbf.players
        view = np.zeros((len(LAYERS), self.field_size, self.field_size), dtype=np.float32)
        view[0][players[f].position] = players[f].level
        view[1] = field
        view[2][players[o].position] = players[o].level
        view[3] = (field == 0) & (view[0] == 0) & (view[2] == 0)
        return view

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view over its last 3 steps, oldest first, (3, 4, F, F)."""
        self._require_started()
        i = self._agent_index(agent)
        return np.stack([obs[i] for obs in self._history])

    # ----------------------------------------------------------------- state access

    @property
    def lbf(self) -> _LbfEnv:
        """The wrapped lbforaging env (read ``field`` and ``players``; do not step it directly)."""
        return self._lbf

    def agent_goal(self, agent: str) -> str:
        """The goal of ``agent`` (always ``collect_food``)."""
        self._agent_index(agent)
        return GOALS[0]

    def set_state(
        self,
        field: ArrayLike,
        positions: Sequence[tuple[int, int]],
        levels: Sequence[int],
    ) -> dict[str, np.ndarray]:
        """Lay out food and players by hand (tests, scripted scenarios); returns the new task views.

        ``field`` holds food levels (0 = empty), ``positions`` are (row, col) per agent.
        """
        self._require_started()
        grid = np.asarray(field, dtype=np.int32)
        n = len(self.possible_agents)
        if grid.shape != (self.field_size, self.field_size) or grid.min() < 0:
            size = self.field_size
            raise ValueError(f"field must be a non-negative {size}×{size} grid of food levels")
        if len(positions) != n or len(levels) != n:
            raise ValueError(f"need one position and one level per agent ({n})")
        cells = {tuple(p) for p in positions}
        if len(cells) != n or any(grid[p] != 0 for p in cells):
            raise ValueError(f"positions must be distinct empty cells, got {list(positions)}")
        self._lbf.field = grid.copy()
        for player, pos, level in zip(self._lbf.players, positions, levels, strict=True):
            player.position = (int(pos[0]), int(pos[1]))
            player.level = int(level)
        # lbforaging caches each player's valid moves and normalises rewards by the food it
        # spawned: bring both in line with the new layout.
        self._lbf._gen_valid_moves()
        self._lbf._food_spawned = float(grid.sum())
        self._food_total = int(grid.sum())
        obs = self._observe()
        self._history = [*self._history[1:], obs]
        return dict(zip(self.possible_agents, obs, strict=True))

    # ----------------------------------------------------------------- rendering

    def render(self) -> np.ndarray | str | None:
        """An RGB frame (H, W, 3) uint8 for ``rgb_array``, a text grid for ``ansi``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; nothing to draw")
            return None
        self._require_started()
        if self.render_mode == "ansi":
            return self._render_text()
        return self._render_rgb()

    def _render_text(self) -> str:
        field = self._lbf.field
        tokens = [[" ." if v == 0 else f"*{v}" for v in row] for row in field.tolist()]
        for i, player in enumerate(self._lbf.players):
            r, c = player.position
            tokens[r][c] = f"{_AGENT_LETTERS[i]}{player.level}"
        lines = [
            f"step {self._steps}/{self.max_steps}  food left {int(field.sum())}/{self._food_total}",
            "   " + " ".join(f"{c:>2}" for c in range(self.field_size)),
        ]
        lines += [f"{r:>2} " + " ".join(row) for r, row in enumerate(tokens)]
        lines.append("*k food of level k; Xk agent X (A = agent_0, …) of level k")
        return "\n".join(lines)

    def _render_rgb(self) -> np.ndarray:
        from PIL import Image, ImageDraw, ImageFont

        px, size = self.cell_pixels, self.field_size
        image = Image.new("RGB", (px * size, px * size), (250, 250, 245))
        draw = ImageDraw.Draw(image)
        font = ImageFont.load_default(size=max(8, px // 2))
        for k in range(1, size):
            draw.line([(k * px, 0), (k * px, size * px)], fill=(200, 200, 200))
            draw.line([(0, k * px), (size * px, k * px)], fill=(200, 200, 200))
        pad = px // 8
        for (r, c), level in np.ndenumerate(self._lbf.field):
            if level:
                box = [c * px + pad, r * px + pad, (c + 1) * px - pad, (r + 1) * px - pad]
                draw.rectangle(box, fill=(120, 190, 60), outline=(40, 90, 20))
                draw.text(
                    ((c + 0.5) * px, (r + 0.5) * px),
                    str(level),
                    fill=(0, 0, 0),
                    font=font,
                    anchor="mm",
                )
        for i, player in enumerate(self._lbf.players):
            r, c = player.position
            box = [c * px + pad, r * px + pad, (c + 1) * px - pad, (r + 1) * px - pad]
            draw.ellipse(box, fill=_AGENT_COLOURS[i % len(_AGENT_COLOURS)], outline=(0, 0, 0))
            draw.text(
                ((c + 0.5) * px, (r + 0.5) * px),
                str(player.level),
                fill=(255, 255, 255),
                font=font,
                anchor="mm",
            )
        return np.asarray(image, dtype=np.uint8).copy()

    def close(self) -> None:
        """Nothing to release (lbforaging's pyglet viewer is never opened)."""

    # ----------------------------------------------------------------- internals

    def _observe(self) -> np.ndarray:
        """Task views of all agents, (n, 4, F, F) float32."""
        field = self._lbf.field
        players = self._lbf.players
        n, size = len(players), self.field_size
        # One shared frame (everyone in the "others" layer), then per-agent scalar fixes:
        # for at most five agents, scalar writes beat fancy indexing by several microseconds.
        frame = np.zeros((len(LAYERS), size, size), dtype=np.float32)
        frame[1] = field
        others = frame[2]
        for p in players:
            others[p.position] = p.level
        frame[3] = (field == 0) & (others == 0)
        obs = np.empty((n, len(LAYERS), size, size), dtype=np.float32)
        obs[:] = frame
        for i, p in enumerate(players):
            r, c = p.position
            obs[i, 0, r, c] = p.level
            obs[i, 2, r, c] = 0.0
        return obs

    def _infos(
        self, food: list[float], food_others: list[float], *, remaining: int
    ) -> dict[str, dict[str, Any]]:
        completed = remaining == 0
        collected = self._food_collected
        others_collected = self._food_others_collected
        players = self._lbf.players
        return {
            agent: {
                "goal": GOALS[0],
                "level": int(players[i].level),
                "food": food[i],
                "food_collected": collected[i],
                "food_others": food_others[i],
                "food_others_collected": others_collected[i],
                "food_remaining": remaining,
                "completed": completed,
            }
            for i, agent in enumerate(self.agents)
        }

    def _joint_action(self, actions: dict[str, Any]) -> tuple[int, ...]:
        if len(actions) != len(self.agents) or any(a not in self._index for a in actions):
            missing = [a for a in self.agents if a not in actions]
            extra = [a for a in actions if a not in self.agents]
            raise ValueError(
                f"actions must cover exactly {self.agents}; missing {missing}, extra {extra}"
            )
        return tuple(_action_value(a, actions[a], len(ACTIONS)) for a in self.agents)

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}") from None

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError("call reset() first")


def coordinate_views(lbf: Any, food_count: int) -> np.ndarray:
    """(players, 3 + 3 · food_count) float32: each lbforaging player's (row, col, level), then
    every food's (row, col, level) in row-major order, padded with (-1, -1, 0) for food eaten."""
    rows, cols = np.nonzero(lbf.field)
    food = np.full((food_count, 3), (-1.0, -1.0, 0.0), dtype=np.float32)
    n = min(len(rows), food_count)
    food[:n, 0], food[:n, 1], food[:n, 2] = rows[:n], cols[:n], lbf.field[rows[:n], cols[:n]]
    out = np.empty((len(lbf.players), 3 + 3 * food_count), dtype=np.float32)
    out[:, 3:] = food.reshape(-1)
    for i, player in enumerate(lbf.players):
        out[i, 0], out[i, 1] = player.position
        out[i, 2] = player.level
    return out


def _no_flat_observation() -> tuple[()]:
    """Stands in for lbforaging's ``_make_gym_obs`` when its result is not wanted."""
    return ()


def _check_goal(goal: Any) -> None:
    if goal not in GOALS:
        raise ValueError(f"unknown foraging goal {goal!r}; goals: {', '.join(GOALS)}")


def _action_value(agent: str, action: Any, count: int) -> int:
    """An action as an int in [0, count); a ValueError naming the agent and the value otherwise."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action.item()
    if isinstance(action, bool | np.bool_) or not isinstance(action, int | np.integer):
        raise ValueError(f"invalid action {action!r} for {agent}: expected an int in 0…{count - 1}")
    if not 0 <= action < count:
        raise ValueError(f"invalid action {action!r} for {agent}: expected an int in 0…{count - 1}")
    return int(action)


def _check_nonneg(name: str, value: Any) -> None:
    check_number_option(name, value, 0.0)
