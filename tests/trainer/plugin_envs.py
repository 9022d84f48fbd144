"""Plugin environments for the tests of `coexist env check` and of the plugin registry: one that
keeps the contract (a corridor where each agent walks to its goal cell) and broken ones, each
breaking one thing. Named as ``tests.trainer.plugin_envs:FACTORY``."""

from __future__ import annotations

import functools
import itertools
from collections import deque
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from trainer.envs.base import GI_HISTORY, CoexistEnvMixin, EnvSpec, check_int_option, construct

CELLS = 7


class Corridor(ParallelEnv, CoexistEnvMixin):
    """Agents on a line of 7 cells; each is rewarded at its goal's cell. 20 steps an episode."""

    metadata: ClassVar[dict[str, Any]] = {"name": "corridor", "render_modes": []}
    goals: tuple[str, ...] = ("left", "middle", "right")  # at cells 0, 3 and 6
    name = "corridor"
    action_count = 3
    max_steps = 20

    def __init__(self, n_agents: int = 2) -> None:
        check_int_option("n_agents", n_agents, 1, 4)
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._rng = np.random.default_rng(0)
        self._pos: dict[str, int] = {}
        self._goal: dict[str, str] = {}
        self._history: dict[str, deque[np.ndarray]] = {}
        self._t = 0

    def spec(self) -> EnvSpec:
        size = self._size()
        return EnvSpec(self.name, {"task": (size,), "interaction": (size,),
                                   "goal_inference": (GI_HISTORY, size)},
                       self.action_count, self.goals, {"n_agents": len(self.possible_agents)}, max_agents=4)

    def _size(self) -> int:
        return 2 * CELLS + len(self.goals)

    @functools.cache  # noqa: B019 - one space per agent, as PettingZoo asks
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (self._size(),), np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(3)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        goals = (options or {}).get("goals")
        if goals is not None:
            unknown = [g for g in goals if g not in self.goals]
            if unknown:
                raise ValueError(f"unknown goal(s) {unknown}; known: {list(self.goals)}")
        for i, a in enumerate(self.agents):
            self._pos[a] = self._start()
            self._goal[a] = goals[i] if goals is not None else self.goals[int(self._rng.integers(3))]
        self._t = 0
        self._history = {a: deque([self.task_observation(a)] * GI_HISTORY, maxlen=GI_HISTORY)
                         for a in self.agents}
        return ({a: self.task_observation(a) for a in self.agents},
                {a: {"goal": self._goal[a]} for a in self.agents})

    def _start(self) -> int:
        return int(self._rng.integers(CELLS))

    def step(self, actions: dict[str, int]) -> tuple[Any, Any, Any, Any, Any]:
        for a, act in actions.items():
            self._pos[a] = int(np.clip(self._pos[a] + (-1, 0, 1)[int(act)], 0, CELLS - 1))
        self._t += 1
        for a in self.agents:
            self._history[a].append(self.task_observation(a))
        obs = {a: self.task_observation(a) for a in self.agents}
        rewards = {a: float(self._pos[a] == 3 * self.goals.index(self._goal[a])) for a in self.agents}
        over = self._t >= self.max_steps
        terminations = {a: False for a in self.agents}
        truncations = {a: over for a in self.agents}
        infos: dict[str, dict[str, Any]] = {a: {} for a in self.agents}
        if over:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _cells(self, agent: str) -> np.ndarray:
        v = np.zeros(CELLS, np.float32)
        v[self._pos[agent]] = 1.0
        return v

    def _goal_vec(self, agent: str) -> np.ndarray:
        v = np.zeros(len(self.goals), np.float32)
        v[self.goals.index(self._goal[agent])] = 1.0
        return v

    def task_observation(self, agent: str) -> np.ndarray:
        others = np.zeros(CELLS, np.float32)
        for b in self.possible_agents:
            if b != agent and b in self._pos:
                others[self._pos[b]] = 1.0
        return np.concatenate([self._cells(agent), self._goal_vec(agent), others])

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        return np.concatenate([self._cells(focal), self._goal_vec(other), self._cells(other)])

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        return np.stack(list(self._history[agent]))


def good(**options: Any) -> Corridor:
    return construct(Corridor, "corridor", options)


# -- each of these breaks one thing ------------------------------------------------------------


def raises(**options: Any) -> Any:
    raise RuntimeError("the simulator could not start")


class _NoGI(Corridor):
    goal_inference_observation = None  # type: ignore[assignment]


def no_gi_view(**options: Any) -> Any:
    return construct(_NoGI, "corridor", options)


class _WrongShape(Corridor):
    def task_observation(self, agent: str) -> np.ndarray:
        return super().task_observation(agent)[:-1]


def wrong_shape(**options: Any) -> Any:
    return construct(_WrongShape, "corridor", options)


class _Float64(Corridor):
    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        return super().interaction_observation(focal, other).astype(np.float64)


def float64(**options: Any) -> Any:
    return construct(_Float64, "corridor", options)


class _NewestFirst(Corridor):
    def goal_inference_observation(self, agent: str) -> np.ndarray:
        return np.stack(list(self._history[agent])[::-1])


def newest_first(**options: Any) -> Any:
    return construct(_NewestFirst, "corridor", options)


class _Unseeded(Corridor):
    _starts = itertools.count()

    def _start(self) -> int:
        # Not from reset(seed=...), and never the same twice running: a clock-drawn start matched
        # the one before 1 time in CELLS, and the check then had nothing to catch.
        return next(self._starts) % CELLS


def unseeded(**options: Any) -> Any:
    return construct(_Unseeded, "corridor", options)


class _MoreActions(Corridor):
    action_count = 4


def wrong_action_count(**options: Any) -> Any:
    return construct(_MoreActions, "corridor", options)


class _Blind(Corridor):
    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        return np.concatenate([self._cells(focal), np.zeros(len(self.goals) + CELLS, np.float32)])


def blind_interaction(**options: Any) -> Any:
    return construct(_Blind, "corridor", options)


class _StrayGoal(Corridor):
    def goals_for(self, agent: str) -> tuple[str, ...]:
        return ("left", "upstairs")


def stray_goal(**options: Any) -> Any:
    return construct(_StrayGoal, "corridor", options)


class _Lenient(Corridor):
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        goals = (options or {}).get("goals")
        if goals is not None and any(g not in self.goals for g in goals):
            options = {}  # an unknown goal silently ignored
        return super().reset(seed=seed, options=options)


def accepts_unknown_goal(**options: Any) -> Any:
    return construct(_Lenient, "corridor", options)


class _BadGoalName(Corridor):
    goals = ("Left", "middle", "right")  # the store's names are lowercase


def bad_goal_name(**options: Any) -> Any:
    return construct(_BadGoalName, "corridor", options)


class _OddAgents(Corridor):
    def __init__(self, n_agents: int = 2) -> None:
        super().__init__(n_agents)
        self.possible_agents = [f"robot_{i}" for i in range(n_agents)]


def odd_agent_names(**options: Any) -> Any:
    return construct(_OddAgents, "corridor", options)


class _Untold(Corridor):
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        obs, _ = super().reset(seed=seed, options=options)
        return obs, {a: {} for a in self.agents}


def goal_not_in_infos(**options: Any) -> Any:
    return construct(_Untold, "corridor", options)
