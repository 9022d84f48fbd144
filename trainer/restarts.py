"""Restarts: a PPO run abandoned early and started over with another seed, under a rule.

PPO's seed lottery on sparse rewards is real here (a right-room cooking recipe that never once
delivers in 10000 episodes delivers by episode 1600 with another seed). A plan's ``restart``
table is a :class:`RestartRule`; :func:`train_with_restarts` runs :func:`trainer.ppo.train` under
it and records every attempt, resuming in the attempt it was in when a checkpoint is there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer.checkpoint import Checkpoint, random_streams, restore_random_streams
from trainer.config import check_ints, from_table
from trainer.ppo import LearnerEnv, PPOConfig, ProgressCallback, TrainResult, train


@dataclass(frozen=True)
class RestartRule:
    """When a run is abandoned and started over with another seed (a plan's ``restart`` table).

    A run whose completion rate over the ``window`` episodes up to episode ``by_episode`` is below
    ``min_completion`` is stopped there; attempt k (0-based) trains with seed ``seed + 1000·k``, and
    the last of ``attempts`` always runs its whole budget. The rule only reads the episode log, so
    an attempt it keeps is bit-identical to the same seed's run without it. This is the usual remedy
    for PPO's seed lottery on sparse rewards (a right-room recipe that never once delivers in 10000
    episodes, while the same recipe delivers by episode 1600 with another trajectory).
    """

    by_episode: int
    """The episode at which the completion rate is checked."""
    min_completion: float
    """An attempt below this completion rate over the window is abandoned."""
    window: int = 500
    """How many episodes up to ``by_episode`` the rate is taken over."""
    attempts: int = 3
    """At most this many runs; the last one is never abandoned."""

    def __post_init__(self) -> None:
        check_ints(self, "restart", ("by_episode", "window", "attempts"))
        if self.window > self.by_episode:
            raise ValueError(f"restart.window ({self.window}) must not exceed restart.by_episode "
                             f"({self.by_episode})")
        rate = self.min_completion
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0.0 < rate <= 1.0:
            raise ValueError(f"restart.min_completion must be a number in (0, 1], got {rate!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RestartRule:
        """A rule from a plan's ``restart`` table; unknown keys are an error naming them."""
        return from_table(cls, values, "restart")

    def window_completion(self, completed: list[bool]) -> float | None:
        """The completion rate the rule judges, once ``by_episode`` episodes have finished."""
        if len(completed) < self.by_episode:
            return None
        return float(np.mean(completed[self.by_episode - self.window:self.by_episode]))

    def seed(self, seed: int, attempt: int) -> int:
        """The training seed of attempt ``attempt`` of a job seeded ``seed``."""
        return seed + 1000 * attempt


def train_with_restarts(
    env: LearnerEnv,
    spec: dict[str, Any],
    config: PPOConfig,
    *,
    episodes: int,
    seed: int,
    rule: RestartRule | None,
    progress: ProgressCallback | None = None,
    checkpoint: Checkpoint | None = None,
) -> tuple[TrainResult, list[dict[str, Any]]]:
    """:func:`train`, started over under ``rule`` (none: one run); (kept run, every attempt's record).
    With ``checkpoint``, a stopped job resumes in the attempt it was in."""
    saved = checkpoint.load() if checkpoint is not None else None
    first = int(saved.state.get("attempt", 0)) if saved is not None else 0
    attempts: list[dict[str, Any]] = list(saved.state.get("attempts", [])) if saved is not None else []
    count = rule.attempts if rule is not None else 1
    if saved is not None and "runner" not in saved.state and "env_streams" in saved.state:
        # A marker between attempts: the env's streams as the abandoned attempt left them (a
        # partner's sampler goes on across attempts). One reset makes the lazily made ones exist.
        env.reset(seed=seed)
        restore_random_streams(env, saved.state["env_streams"])
    for attempt in range(min(first, count - 1), count):
        attempt_seed = rule.seed(seed, attempt) if rule is not None else seed
        last = attempt == count - 1
        report = progress
        if rule is not None and progress is not None:
            def report(stats: dict[str, float], attempt: int = attempt) -> None:
                progress(stats | {"attempt": float(attempt + 1)})
        result = train(env, spec, config, episodes=episodes, seed=attempt_seed, progress=report,
                       abandon_below=None if last else rule, checkpoint=checkpoint,
                       checkpoint_extra={"attempt": attempt, "attempts": list(attempts)})
        record: dict[str, Any] = {
            "attempt": attempt, "seed": attempt_seed, "episodes": len(result.episodes.returns),
            "env_steps": result.env_steps, "wall_time_s": round(result.wall_time_s, 3),
            "abandoned": result.abandoned,
        }
        if rule is not None:
            record["window_completion"] = rule.window_completion(result.episodes.completed)
        attempts.append(record)
        if not result.abandoned:
            return result, attempts
        if checkpoint is not None:  # a stop before the next attempt's first save resumes there
            checkpoint.save({"attempt": attempt + 1, "attempts": list(attempts),
                             "env_streams": random_streams(env)})
        if progress is not None:
            progress({"episodes": float(record["episodes"]), "attempt": float(attempt + 1),
                      "abandoned": 1.0, "window_completion": float(record["window_completion"])})
    raise AssertionError("the last attempt is never abandoned")
