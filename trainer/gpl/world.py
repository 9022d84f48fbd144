"""The open foraging world GPL trains and is evaluated in (:class:`OpenForaging`): teammates
enter and leave between steps; the teammates' batched task-policy actions."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from policy_store.networks.numpy_forward import FastNetwork, sample_actions
from trainer import envs
from trainer.envs.foraging import coordinate_views
from trainer.gpl.config import LEARNER, OBSERVATIONS, TURNOVERS, GPLConfig

# ---------------------------------------------------------------------------------------------
# The open team: foraging with teammates entering and leaving


class OpenForaging:
    """One foraging episode whose teammates enter and leave between steps.

    ``slots`` agents at most, the learner always in slot 0. The game is the project's foraging
    env (lbforaging underneath); a teammate that leaves has its lbforaging player taken off the
    field, one that enters gets a new player on a random free cell with a random level. Views are
    the env's own task views of whoever is present. Teammates come and go by ``turnover``
    (``GPLConfig.turnover``): by chance each step, or by timers.
    """

    def __init__(self, slots: int, options: dict[str, Any], rng: np.random.Generator, *,
                 min_agents: int = 1, leave_probability: float = 0.0,
                 enter_probability: float = 0.0, turnover: str = "chance",
                 stay_steps: tuple[int, ...] = (10, 19), absent_steps: tuple[int, ...] = (15, 24),
                 observation: str = "grid") -> None:
        if turnover not in TURNOVERS:
            raise ValueError(f"turnover must be one of {list(TURNOVERS)}, got {turnover!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {observation!r}")
        opts = {k: v for k, v in options.items() if k not in ("n_agents", "goals")}
        self.env = envs.make("foraging", n_agents=slots, **opts)
        self.slots, self.rng = slots, rng
        self.min_agents = min(min_agents, slots)
        self.leave_probability, self.enter_probability = leave_probability, enter_probability
        self.turnover, self.stay_steps, self.absent_steps = turnover, stay_steps, absent_steps
        self.view_shape = tuple(self.env.spec().observation_shapes["task"])
        self.observation = observation
        self.input_shape = (self.view_shape if observation == "grid"
                            else (self.env.coordinate_size,))
        """What the GPL network reads of each slot (:meth:`inputs`)."""
        self.max_steps = self.env.max_steps
        self.step_penalty = self.env.step_penalty
        self.players: list[Any] = []
        self.present = np.zeros(slots, dtype=bool)
        self.timer = np.zeros(slots, dtype=np.int64)
        """``timers``: steps a present teammate still stays, or an absent one still waits."""
        self.t = 0

    @classmethod
    def for_config(cls, config: GPLConfig, options: dict[str, Any], rng: np.random.Generator) -> OpenForaging:
        """The open episode ``config`` trains in."""
        return cls(config.max_agents, options, rng, min_agents=config.min_agents,
                   leave_probability=config.leave_probability, enter_probability=config.enter_probability,
                   turnover=config.turnover, stay_steps=config.stay_steps, absent_steps=config.absent_steps,
                   observation=config.observation)

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """A new episode with a random team size in [min_agents, slots]; (views, mask)."""
        lbf = self.env.lbf
        if self.players:  # every slot's player back on the field: lbforaging spawns them all
            lbf.players = list(self.players)
        self.env.reset(seed=seed)
        self.players = list(lbf.players)
        size = int(self.rng.integers(self.min_agents, self.slots + 1))
        self.present[:] = False
        self.present[0] = True
        if size > 1:
            self.present[1 + self.rng.permutation(self.slots - 1)[:size - 1]] = True
        if self.turnover == "timers":
            for s in range(1, self.slots):
                self.timer[s] = self._draw(self.stay_steps if self.present[s] else self.absent_steps)
        self._sync()
        self.t = 0
        return self.observe(), self.present.copy()

    def _draw(self, span: tuple[int, ...]) -> int:
        return int(self.rng.integers(span[0], span[1] + 1))

    def _sync(self) -> None:
        lbf = self.env.lbf
        lbf.players = [self.players[s] for s in np.flatnonzero(self.present)]
        lbf._gen_valid_moves()

    def observe(self) -> np.ndarray:
        """(slots, *view): each present agent's task view; zeros for absent slots."""
        out = np.zeros((self.slots, *self.view_shape), dtype=np.float32)
        out[self.present] = self.env._observe()  # the env's own view builder, on who is present
        return out

    def inputs(self, views: np.ndarray) -> np.ndarray:
        """(slots, *input_shape): what the GPL network reads of each slot (zeros for absent ones),
        given this step's task views from :meth:`observe`."""
        if self.observation == "grid":
            return views
        out = np.zeros((self.slots, *self.input_shape), dtype=np.float32)
        out[self.present] = coordinate_views(self.env.lbf, int(self.env.food_count))
        return out

    def step(self, actions: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """Act for the present slots; (each slot's share of the food loaded, the whole level of the
        food each slot helped load, terminated, truncated).

        Call :meth:`change_team` and :meth:`observe` after it for the next step's team and views.
        """
        lbf = self.env.lbf
        present = np.flatnonzero(self.present)
        before = lbf.field.copy()
        _, rewards, _, _, _ = lbf.step(tuple(int(actions[int(s)]) for s in present))
        food, full = np.zeros(self.slots), np.zeros(self.slots)
        total = float(lbf._food_spawned)  # lbforaging normalises by the food spawned: undone here
        eaten = (before > 0) & (lbf.field == 0)
        for s, r in zip(present, rewards, strict=True):
            if r > 0:
                food[s] = round(r * total, 9)
                full[s] = _loaded_level(before, eaten, self.players[s].position)
        self.t += 1
        terminated = int(lbf.field.sum()) == 0
        truncated = not terminated and self.t >= self.max_steps
        return food, full, terminated, truncated

    def change_team(self) -> list[int]:
        """Teammates leave and enter; the slots that entered (their history restarts)."""
        if self.turnover == "timers":
            leaving, entering = self._by_timers()
        elif self.leave_probability == 0.0 and self.enter_probability == 0.0:
            return []
        else:
            leaving = [s for s in range(1, self.slots)
                       if self.present[s] and self.rng.random() < self.leave_probability]
            self.present[leaving] = False
            entering = [s for s in range(1, self.slots)
                        if not self.present[s] and s not in leaving
                        and self.rng.random() < self.enter_probability]
        entered = [s for s in entering if self._enter(s)]
        if leaving or entered:
            self._sync()
        return entered

    def _by_timers(self) -> tuple[list[int], list[int]]:
        """GPL's open LBF: stays and absences run down; those due leave while two agents remain
        (the learner keeps a teammate), those due enter while a slot of the team is free."""
        self.timer[1:] -= 1
        due = [s for s in range(1, self.slots) if self.present[s] and self.timer[s] <= 0]
        leaving = due[:max(0, int(self.present.sum()) - 2)]  # the rest stay until a later step
        for s in leaving:
            self.present[s] = False
            self.timer[s] = self._draw(self.absent_steps)
        entering = [s for s in range(1, self.slots)
                    if not self.present[s] and s not in leaving and self.timer[s] <= 0]
        return leaving, entering

    def _enter(self, slot: int) -> bool:
        """A new player for ``slot`` on a random free cell with a random level; false if none is free."""
        cell = self._free_cell()
        if cell is None:
            return False
        level = int(self.rng.integers(self.env.min_player_level, self.env.max_player_level + 1))
        self.players[slot].setup(cell, level, self.env.lbf.field_size)
        self.present[slot] = True
        if self.turnover == "timers":
            self.timer[slot] = self._draw(self.stay_steps)
        return True

    def _free_cell(self) -> tuple[int, int] | None:
        lbf = self.env.lbf
        free = lbf.field == 0
        for s in np.flatnonzero(self.present):
            free[self.players[s].position] = False
        cells = np.argwhere(free)
        if len(cells) == 0:
            return None
        r, c = cells[int(self.rng.integers(len(cells)))]
        return int(r), int(c)

    def reward(self, config: GPLConfig, food: np.ndarray, full: np.ndarray) -> float:
        """The learner's reward for a step (``config``'s team_reward and full_food), less its step
        penalty."""
        if config.team_reward:
            paid = float(food.sum())
        else:
            paid = float(full[LEARNER] if config.full_food else food[LEARNER])
        return paid - self.step_penalty

    @property
    def cleared(self) -> bool:
        """All food loaded."""
        return int(self.env.lbf.field.sum()) == 0


def _loaded_level(before: np.ndarray, eaten: np.ndarray, position: tuple[int, int]) -> float:
    """The level of the food a loader next to ``position`` took this step (the highest, should two
    foods beside it have gone at once)."""
    r, c = position
    levels = [before[y, x] for y, x in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
              if 0 <= y < before.shape[0] and 0 <= x < before.shape[1] and eaten[y, x]]
    return float(max(levels, default=0.0))


def teammate_actions(task_policy: FastNetwork, views: np.ndarray, mask: np.ndarray,
                     rng: np.random.Generator, *, learner: bool = False) -> np.ndarray:
    """(B, slots) actions of rows' views (B, slots, *view) and who is present (B, slots): every
    present teammate samples the task policy, all of them in one batched forward. The learner's
    column is 0 unless ``learner``, when it samples the task policy too."""
    actions = np.zeros(mask.shape, dtype=np.int64)
    acting = np.array(mask, dtype=bool)
    acting[:, LEARNER] = learner
    if acting.any():
        actions[acting] = sample_actions(task_policy.forward_many("policy", views[acting]), rng)
    return actions
