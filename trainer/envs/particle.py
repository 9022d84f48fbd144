"""Multi-particle navigation with 35 goal areas (the paper's particle environment, §4).

The world is the unit square, x to the right and y *down* (row 0 at the top, as in an image).
Agents are point masses with MPE-style damped dynamics, pushed by five discrete actions. Each agent
has a goal area out of 35 over a 5 × 5 raster — the 25 cells ``a0`` … ``e4`` (column letter, row
digit), the 5 columns ``a`` … ``e`` and the 5 rows ``0`` … ``4`` — and inside it a *preferred area*,
the goal area shrunk to half its width and half its height about its centre. Agent ``i``'s reward::

    r_i = −d(p_i, goal_area_i) − preferred_area_weight · Σ_{j≠i} d(p_j, preferred_area_i)

with ``d`` the Euclidean distance to an axis-aligned rectangle (0 inside it). So the others can help
agent ``i`` by moving into its preferred area. The full reference: ``docs/env-particle.md``.

One module for one environment (dynamics, goal areas, rewards, views), read against its reference.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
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

RASTER = 5
COLUMNS = "abcde"
ROWS = "01234"

GOALS: tuple[str, ...] = (
    tuple(f"{c}{r}" for c in COLUMNS for r in ROWS) + tuple(COLUMNS) + tuple(ROWS)
)
"""The 35 goal areas in their fixed order: cells a0, a1, …, e4, columns a … e, rows 0 … 4."""


def _area_bounds(goal: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x_lo, y_lo), (x_hi, y_hi) of a goal area; a column spans all rows, a row all columns."""
    cell = 1.0 / RASTER
    x_lo, x_hi, y_lo, y_hi = 0.0, 1.0, 0.0, 1.0
    for ch in goal:
        if ch in COLUMNS:
            x_lo, x_hi = COLUMNS.index(ch) * cell, (COLUMNS.index(ch) + 1) * cell
        else:
            y_lo, y_hi = ROWS.index(ch) * cell, (ROWS.index(ch) + 1) * cell
    return (x_lo, y_lo), (x_hi, y_hi)


def _shrunk(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rectangle with half the width and half the height about the same centre."""
    centre, half = (lo + hi) / 2, (hi - lo) / 4
    return centre - half, centre + half


AREA_LO = np.array([_area_bounds(g)[0] for g in GOALS])
AREA_HI = np.array([_area_bounds(g)[1] for g in GOALS])
PREFERRED_LO, PREFERRED_HI = _shrunk(AREA_LO, AREA_HI)

ACTIONS = ("stay", "right", "down", "left", "up")
# Unit push per action in (x, y); y grows downwards, so "down" is +y.
ACTION_DIRECTIONS = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

MAX_AGENTS = 5

RENDER_MODES = ("rgb_array", "ansi")

LAYERS = ("own_position", "own_velocity", "others_position", "others_velocity")

_AGENT_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14))


def goal_index(goal: str) -> int:
    """The index of ``goal`` in :data:`GOALS`; a clear ``ValueError`` for an unknown one."""
    try:
        return GOALS.index(goal)
    except ValueError:
        raise ValueError(
            f"unknown particle goal {goal!r}; goals are the cells a0…e4, the columns a…e "
            "and the rows 0…4"
        ) from None


def rectangle_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point to the axis-aligned rectangle [lo, hi] (0 inside)."""
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.sqrt((gap * gap).sum(axis=-1))


def env(**options: Any) -> ParticleEnv:
    """Build the particle environment; unknown option names are a ``ValueError``."""
    result: ParticleEnv = construct(ParticleEnv, "particle", options)
    return result


class ParticleEnv(ParallelEnv, CoexistEnvMixin):
    """Particle navigation as a PettingZoo ParallelEnv; see the module docstring and the docs."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "particle_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
        "is_parallelizable": True,
    }
    goals = GOALS

    def __init__(
        self,
        *,
        n_agents: int = 2,
        goals: Sequence[str] | None = None,
        max_steps: int = 50,
        grid_size: int = 10,
        preferred_area_weight: float = 1.0,
        accel: float = 2.5,
        damping: float = 0.25,
        dt: float = 0.1,
        max_speed: float | None = None,
        velocity_horizon: float = 0.2,
        render_mode: str | None = None,
        render_size: int = 320,
    ) -> None:
        """Options and defaults as documented in ``docs/env-particle.md``."""
        check_int_option("n_agents", n_agents, 1, MAX_AGENTS)
        check_int_option("max_steps", max_steps, 1, 10**9)
        check_int_option("grid_size", grid_size, 2, 256)
        check_int_option("render_size", render_size, 16, 4096)
        check_number_option("preferred_area_weight", preferred_area_weight, 0.0)
        check_number_option("accel", accel, 0.0)
        check_number_option("dt", dt, 0.0, strict=True)
        check_number_option("velocity_horizon", velocity_horizon, 0.0)
        check_number_option("damping", damping, 0.0)
        if damping > 1.0:
            raise ValueError(f"option 'damping' must lie in [0, 1], got {damping!r}")
        if max_speed is not None:
            check_number_option("max_speed", max_speed, 0.0, strict=True)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; supported: {', '.join(RENDER_MODES)} or None"
            )
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._fixed_goals = None if goals is None else self._goal_indices(goals, "goals")
        self.max_steps = max_steps
        self.grid_size = grid_size
        self.preferred_area_weight = float(preferred_area_weight)
        self.accel = float(accel)
        self.damping = float(damping)
        self.dt = float(dt)
        self.max_speed = None if max_speed is None else float(max_speed)
        self.velocity_horizon = float(velocity_horizon)
        self.render_mode = render_mode
        self.render_size = render_size

        shape = (len(LAYERS), grid_size, grid_size)
        high = float(max(1, n_agents - 1))
        self._observation_spaces = {
            a: spaces.Box(0.0, high, shape, dtype=np.float32) for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(len(ACTIONS)) for a in self.possible_agents}

        self._not_self = ~np.eye(n_agents, dtype=bool)
        self._pos = np.zeros((n_agents, 2))
        self._vel = np.zeros((n_agents, 2))
        self._goal_idx = np.zeros(n_agents, dtype=np.int64)
        self._steps = 0
        self._reached = np.zeros(n_agents, dtype=bool)
        self._history: list[np.ndarray] = []
        self._started = False
        self.np_random: np.random.Generator | None = None

    # ----------------------------------------------------------------- spaces and spec

    def observation_space(self, agent: str) -> spaces.Box:
        """The task view's space (the same object on every call)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """Discrete(5): 0 stay, 1 right, 2 down, 3 left, 4 up."""
        return self._action_spaces[agent]

    def options(self) -> dict[str, Any]:
        """The environment-defining options (JSON-able; no render or goal settings)."""
        return {
            "n_agents": len(self.possible_agents),
            "max_steps": self.max_steps,
            "grid_size": self.grid_size,
            "preferred_area_weight": self.preferred_area_weight,
            "accel": self.accel,
            "damping": self.damping,
            "dt": self.dt,
            "max_speed": self.max_speed,
            "velocity_horizon": self.velocity_horizon,
        }

    def spec(self) -> EnvSpec:
        """Views: task, interaction (4, G, G), goal inference (3, 4, G, G); 5 actions, 35 goals."""
        view = (len(LAYERS), self.grid_size, self.grid_size)
        return EnvSpec(
            name="particle",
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
        """Start an episode; ``options={"goals": [...]}`` sets this episode's goals.

        Other option keys are ignored (PettingZoo's API test passes one).
        """
        if seed is not None or self.np_random is None:
            self.np_random, _ = gymnasium.utils.seeding.np_random(seed)
        n = len(self.possible_agents)
        # Goals are drawn even when given: a seed gives the same start positions whatever the goals.
        drawn = self.np_random.integers(len(GOALS), size=n)
        requested = (options or {}).get("goals")
        if requested is not None:
            self._goal_idx = self._goal_indices(requested, "reset option goals")
        elif self._fixed_goals is not None:
            self._goal_idx = self._fixed_goals.copy()
        else:
            self._goal_idx = drawn
        self._pos = self.np_random.uniform(0.0, 1.0, size=(n, 2))
        self._vel = np.zeros((n, 2))
        self._steps = 0
        self._reached = np.zeros(n, dtype=bool)
        self.agents = self.possible_agents[:]
        self._started = True
        obs = self._observe()
        self._history = [obs] * GI_HISTORY
        distance, others_distance = self._distances()
        self._reached |= distance == 0.0
        infos = self._infos(distance, others_distance, last=False)
        return dict(zip(self.agents, obs, strict=True)), infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Advance every agent one step; each live agent needs an action in 0 … 4."""
        if not self.agents:
            raise RuntimeError("the episode is over (or has not started): call reset() first")
        action_idx = self._action_indices(actions)
        # Semi-implicit Euler: damp, push, then move, so an action shows in the next position.
        # (MPE moves with the old velocity first; this order makes one step's effect observable.)
        vel = self._vel * (1.0 - self.damping) + ACTION_DIRECTIONS[action_idx] * (
            self.accel * self.dt
        )
        if self.max_speed is not None:
            speed = np.sqrt((vel * vel).sum(axis=1, keepdims=True))
            vel = vel * np.minimum(1.0, self.max_speed / np.maximum(speed, 1e-12))
        pos = self._pos + vel * self.dt
        # The square's walls stop an agent: clamp the position, drop the velocity into the wall.
        outside = (pos < 0.0) | (pos > 1.0)
        self._pos = np.minimum(np.maximum(pos, 0.0), 1.0)
        self._vel = np.where(outside, 0.0, vel)
        self._steps += 1

        obs = self._observe()
        self._history = [*self._history[1:], obs]
        distance, others_distance = self._distances()
        self._reached |= distance == 0.0
        rewards = -distance - self.preferred_area_weight * others_distance
        last = self._steps >= self.max_steps
        agents = self.agents
        infos = self._infos(distance, others_distance, last=last)
        observations = dict(zip(agents, obs, strict=True))
        reward_dict = dict(zip(agents, rewards.tolist(), strict=True))
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, last)
        if last:
            self.agents = []
        return observations, reward_dict, terminations, truncations, infos

    # ----------------------------------------------------------------- the three views

    def task_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view (4, G, G): own position, own velocity, others' of both."""
        self._require_started()
        return self._history[-1][self._agent_index(agent)].copy()

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        """The task view of ``focal`` with "others" restricted to ``other``, (4, G, G)."""
        self._require_started()
        f, o = self._agent_index(focal), self._agent_index(other)
        if f == o:
            raise ValueError(f"interaction view needs two different agents, got {focal!r} twice")
        g = self.grid_size
        return np.stack(
            [self._pos_splat[f], self._vel_splat[f], self._pos_splat[o], self._vel_splat[o]]
        ).reshape(len(LAYERS), g, g)

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view over its last 3 steps, oldest first, (3, 4, G, G)."""
        self._require_started()
        i = self._agent_index(agent)
        return np.stack([obs[i] for obs in self._history])

    # ----------------------------------------------------------------- state access

    @property
    def positions(self) -> np.ndarray:
        """Agent positions (n, 2) in (x, y); a copy."""
        return self._pos.copy()

    @property
    def velocities(self) -> np.ndarray:
        """Agent velocities (n, 2) in (x, y) per second; a copy."""
        return self._vel.copy()

    def agent_goal(self, agent: str) -> str:
        """The goal of ``agent`` in the current episode."""
        self._require_started()
        return GOALS[int(self._goal_idx[self._agent_index(agent)])]

    def set_state(
        self, positions: ArrayLike, velocities: ArrayLike | None = None
    ) -> dict[str, np.ndarray]:
        """Place the agents (for tests and scripted scenarios); returns the new task views."""
        self._require_started()
        pos = np.asarray(positions, dtype=np.float64)
        n = len(self.possible_agents)
        if pos.shape != (n, 2) or not np.all((pos >= 0.0) & (pos <= 1.0)):
            raise ValueError(
                f"positions must be ({n}, 2) inside the unit square, got {pos.tolist()}"
            )
        vel = np.zeros((n, 2)) if velocities is None else np.asarray(velocities, dtype=np.float64)
        if vel.shape != (n, 2):
            raise ValueError(f"velocities must be ({n}, 2), got shape {vel.shape}")
        self._pos, self._vel = pos.copy(), vel.copy()
        obs = self._observe()
        self._history = [*self._history[1:], obs]
        return dict(zip(self.possible_agents, obs, strict=True))

    # ----------------------------------------------------------------- rendering

    def render(self) -> np.ndarray | str | None:
        """An RGB frame (H, W, 3) uint8 for ``rgb_array``, a text map for ``ansi``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; nothing to draw")
            return None
        self._require_started()
        if self.render_mode == "ansi":
            return self._render_text()
        return self._render_rgb()

    def _render_rgb(self) -> np.ndarray:
        from PIL import Image, ImageDraw

        size = self.render_size
        radius = max(3.0, size / 40)
        # A margin of one agent radius keeps agents on the walls fully in the picture.
        margin = radius + 1
        scale = size - 2 * margin

        def px(x: float, y: float) -> tuple[float, float]:
            return margin + x * scale, margin + y * scale

        image = Image.new("RGB", (size, size), (255, 255, 255))
        draw = ImageDraw.Draw(image, "RGBA")
        for i, g in enumerate(self._goal_idx):
            colour = _AGENT_COLOURS[i % len(_AGENT_COLOURS)]
            for lo, hi, alpha in (
                (AREA_LO[g], AREA_HI[g], 50),
                (PREFERRED_LO[g], PREFERRED_HI[g], 110),
            ):
                draw.rectangle([px(*lo), px(*hi)], fill=(*colour, alpha))
        for k in range(1, RASTER):
            draw.line([px(k / RASTER, 0), px(k / RASTER, 1)], fill=(190, 190, 190))
            draw.line([px(0, k / RASTER), px(1, k / RASTER)], fill=(190, 190, 190))
        draw.rectangle([px(0, 0), px(1, 1)], outline=(90, 90, 90))
        for i, (x, y) in enumerate(self._pos):
            colour = _AGENT_COLOURS[i % len(_AGENT_COLOURS)]
            cx, cy = px(x, y)
            draw.ellipse(
                [cx - radius, cy - radius, cx + radius, cy + radius],
                fill=colour,
                outline=(0, 0, 0),
            )
            # A tick towards where the velocity layer marks it (velocity_horizon ahead).
            vx, vy = self._vel[i] * self.velocity_horizon * scale
            draw.line([(cx, cy), (cx + vx, cy + vy)], fill=(0, 0, 0), width=2)
        return np.asarray(image, dtype=np.uint8).copy()

    def _render_text(self) -> str:
        width, height = 4 * RASTER, 2 * RASTER
        canvas = [["." for _ in range(width)] for _ in range(height)]
        for i, (x, y) in enumerate(self._pos):
            col = min(int(x * width), width - 1)
            row = min(int(y * height), height - 1)
            canvas[row][col] = str(i)
        header = "   " + "".join(f"{c:<4}" for c in COLUMNS)
        lines = [f"step {self._steps}/{self.max_steps}", header]
        for r, chars in enumerate(canvas):
            label = ROWS[r // 2] if r % 2 == 0 else " "
            lines.append(f"{label}  " + "".join(chars))
        distance, others = self._distances()
        for i, agent in enumerate(self.possible_agents):
            x, y = self._pos[i]
            lines.append(
                f"{i}={agent} goal {GOALS[int(self._goal_idx[i])]:<2} pos ({x:.2f}, {y:.2f}) "
                f"distance {distance[i]:.3f} others_distance {others[i]:.3f}"
            )
        return "\n".join(lines)

    def close(self) -> None:
        """Nothing to release (no window)."""

    # ----------------------------------------------------------------- internals

    def _observe(self) -> np.ndarray:
        """Task views of all agents, (n, 4, G, G) float32; keeps the per-agent splats."""
        g, n = self.grid_size, len(self._pos)
        ahead = np.minimum(np.maximum(self._pos + self._vel * self.velocity_horizon, 0.0), 1.0)
        # One splat for positions and look-ahead points together: half the numpy calls.
        own = self._splat(np.concatenate([self._pos, ahead])).reshape(2, n, g * g)
        self._pos_splat, self._vel_splat = own[0], own[1]
        others = own.sum(axis=1, keepdims=True) - own
        obs = np.empty((n, len(LAYERS), g * g), dtype=np.float32)
        obs[:, 0:2] = own.transpose(1, 0, 2)
        obs[:, 2:4] = others.transpose(1, 0, 2)
        return obs.reshape(n, len(LAYERS), g, g)

    def _splat(self, points: np.ndarray) -> np.ndarray:
        """Bilinear weights of each point over the G × G cell centres, (m, G*G); rows sum to 1."""
        g, m = self.grid_size, len(points)
        f = np.minimum(np.maximum(points * g - 0.5, 0.0), g - 1.0)
        i0 = np.minimum(f.astype(np.int64), g - 2)
        t = f - i0
        w = np.stack([1.0 - t, t], axis=2)  # (m, axis x|y, lower|upper cell)
        weights = (w[:, 1, :, None] * w[:, 0, None, :]).reshape(m, 4)
        idx = (i0[:, 1] * g + i0[:, 0])[:, None] + np.array([0, 1, g, g + 1])
        out = np.zeros((m, g * g), dtype=np.float32)
        out[np.arange(m)[:, None], idx] = weights
        return out

    def _distances(self) -> tuple[np.ndarray, np.ndarray]:
        """Per agent: distance to its goal area, others' summed distance to its preferred area."""
        g = self._goal_idx
        distance = rectangle_distance(self._pos, AREA_LO[g], AREA_HI[g])
        # to_preferred[i, j]: agent j's distance to agent i's preferred area.
        to_preferred = rectangle_distance(
            self._pos[None, :, :], PREFERRED_LO[g][:, None, :], PREFERRED_HI[g][:, None, :]
        )
        others = np.where(self._not_self, to_preferred, 0.0).sum(axis=1)
        return distance, others

    def _infos(
        self, distance: np.ndarray, others_distance: np.ndarray, *, last: bool
    ) -> dict[str, dict[str, Any]]:
        in_area = (distance == 0.0).tolist()
        reached = self._reached.tolist()
        dist, others = distance.tolist(), others_distance.tolist()
        return {
            agent: {
                "goal": GOALS[g],
                "goal_index": g,
                "distance": dist[i],
                "others_distance": others[i],
                "in_area": in_area[i],
                "reached": reached[i],
                "completed": last and in_area[i],
            }
            for i, (agent, g) in enumerate(zip(self.agents, self._goal_idx.tolist(), strict=True))
        }

    def _action_indices(self, actions: dict[str, Any]) -> np.ndarray:
        if len(actions) != len(self.agents) or any(a not in self._index for a in actions):
            missing = [a for a in self.agents if a not in actions]
            extra = [a for a in actions if a not in self.agents]
            raise ValueError(
                f"actions must cover exactly {self.agents}; missing {missing}, extra {extra}"
            )
        out = np.empty(len(self.agents), dtype=np.int64)
        for i, agent in enumerate(self.agents):
            out[i] = _action_value(agent, actions[agent], len(ACTIONS))
        return out

    def _goal_indices(self, goals: Any, what: str) -> np.ndarray:
        if isinstance(goals, str) or not isinstance(goals, Sequence):
            raise ValueError(f"{what} must be a list of goal names, one per agent, got {goals!r}")
        if len(goals) != len(self.possible_agents):
            raise ValueError(
                f"{what} must name one goal per agent ({len(self.possible_agents)}), "
                f"got {list(goals)}"
            )
        return np.array([goal_index(g) for g in goals], dtype=np.int64)

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}") from None

    def _require_started(self) -> None:
        if not self._started:
            raise RuntimeError("call reset() first")


def _action_value(agent: str, action: Any, count: int) -> int:
    """An action as an int in [0, count); a ValueError naming the agent and the value otherwise."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action.item()
    if isinstance(action, bool | np.bool_) or not isinstance(action, int | np.integer):
        raise ValueError(f"invalid action {action!r} for {agent}: expected an int in 0…{count - 1}")
    if not 0 <= action < count:
        raise ValueError(f"invalid action {action!r} for {agent}: expected an int in 0…{count - 1}")
    return int(action)




