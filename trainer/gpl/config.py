"""The GPL baseline's settings (:class:`GPLConfig`) and its network spec (:func:`gpl_spec`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from torch import Tensor

from policy_store.networks import SPEC_FORMAT
from trainer.config import from_table

State = tuple[Tensor, Tensor, Tensor, Tensor]
"""LSTM states per agent: (h, c) of the value's type net, then (h, c) of the agent model's; each
``(batch, agents, type_dim)``."""

LEARNER = 0
"""The learner is the first agent of every row."""

TURNOVERS = ("chance", "timers")
"""How teammates enter and leave an open episode (``GPLConfig.turnover``)."""

OBSERVATIONS = ("grid", "coordinates")
"""What GPL's type inference reads of each agent (``GPLConfig.observation``)."""


@dataclass(frozen=True)
class GPLConfig:
    """GPL-Q's hyperparameters (a plan's ``[gpl].gpl`` table; every field below)."""

    gamma: float = 0.99
    """Discount factor of the Q-learning target."""
    learning_rate: float = 5e-4
    """Adam's step size."""
    parallel_envs: int = 8
    """Open episodes run side by side (GPL trains online on several environments at once)."""
    update_every: int = 4
    """Environment steps (of every parallel episode) between two gradient steps; also the length
    of the truncated back-propagation through the LSTMs."""
    target_tau: float = 0.01
    """Soft target-network update after each gradient step: θ̄ ← τ θ + (1 − τ) θ̄."""
    epsilon_start: float = 1.0
    """ε of ε-greedy exploration at the start."""
    epsilon_end: float = 0.05
    """ε once annealed."""
    epsilon_fraction: float = 0.5
    """Share of the budget (env steps with ``env_steps``, else episodes) over which ε falls
    linearly from start to end."""
    env_steps: int = 0
    """The budget in env steps (the transitions of all parallel episodes together): training stops
    there and ε anneals over it, whatever the machine's speed. 0: the job's episode budget."""
    model_loss_weight: float = 1.0
    """Weight of the agent model's cross-entropy beside the Q-learning loss."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of each step."""
    min_agents: int = 1
    """Fewest agents present (the learner included) when an episode starts."""
    max_agents: int = 3
    """Most agents present at once in training (the learner included)."""
    leave_probability: float = 0.005
    """Chance per step that a present teammate leaves the field."""
    enter_probability: float = 0.01
    """Chance per step that an absent teammate enters (at a random free cell, a random level)."""
    turnover: str = "chance"
    """How teammates come and go: ``chance`` (each step, ``leave_probability`` and
    ``enter_probability``) or ``timers`` (GPL's open LBF: a teammate stays a number of steps drawn
    from ``stay_steps``, then leaves as long as two agents remain, and enters again, with a new
    cell and level, ``absent_steps`` later if a slot is free)."""
    stay_steps: tuple[int, ...] = (10, 19)
    """``timers``: the inclusive range a teammate's stay is drawn from."""
    absent_steps: tuple[int, ...] = (15, 24)
    """``timers``: the inclusive range a teammate's absence is drawn from."""
    observation: str = "grid"
    """What type inference reads of each agent: ``grid``, its task view (4 × F × F); or
    ``coordinates``, the raw numbers GPL's authors use: its own (row, col, level) and every food's
    (``trainer.envs.foraging.coordinate_views``). A ``gpl`` network whose input is 1-D reads
    coordinates."""
    team_reward: bool = True
    """The learner is paid the food the whole team loads (ad hoc teamwork optimises the team's
    return); false: only the food it loads itself. Its step penalty applies either way."""
    full_food: bool = False
    """Without ``team_reward``: each load the learner takes part in pays it the food's whole level
    (GPL's open LBF pays every loader so), not its level-weighted share (lbforaging's)."""
    encoder_hidden: tuple[int, ...] = (128,)
    """Hidden layers of the MLP that encodes an agent's observation before its LSTM."""
    type_dim: int = 64
    """Size of a type vector (the LSTM's hidden state)."""
    utility_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the individual and pairwise utility MLPs."""
    pair_rank: int = 6
    """Rank K of each pairwise utility's factorisation."""
    model_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the agent model's edge and node MLPs."""
    message_dim: int = 32
    """Size of the agent model's edge messages."""
    eval_every: int = 0
    """Env steps between two greedy evaluations during training (0: none). Each plays
    ``eval_episodes`` open episodes on seeds of its own (the training's random streams untouched)
    and records the mean return: the greedy-return curve of the metadata."""
    eval_episodes: int = 8
    """Open episodes of each greedy evaluation."""
    torch_threads: int = 1
    """Torch threads while training (one: jobs run side by side, one per core)."""
    time_limit_s: float = 0.0
    """Stop once this much wall time has passed, with fewer episodes than the budget (0: off).
    A run cut short by it depends on the machine's speed, so it is not reproducible bit for bit;
    the metadata records the episodes actually trained."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError("gamma must be in [0, 1]")
        if self.learning_rate <= 0 or self.target_tau <= 0 or self.target_tau > 1:
            raise ValueError("learning_rate must be positive and target_tau in (0, 1]")
        for name in ("parallel_envs", "update_every", "type_dim", "pair_rank", "message_dim",
                     "torch_threads", "min_agents", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1")
        for name in ("time_limit_s", "env_steps", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative")
        if self.turnover not in TURNOVERS:
            raise ValueError(f"turnover must be one of {list(TURNOVERS)}, got {self.turnover!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {self.observation!r}")
        for name in ("stay_steps", "absent_steps"):
            span = tuple(int(v) for v in getattr(self, name))
            if len(span) != 2 or not 1 <= span[0] <= span[1]:
                raise ValueError(f"{name} must be [low, high] with 1 <= low <= high")
            object.__setattr__(self, name, span)
        if self.max_agents < self.min_agents:
            raise ValueError("max_agents must be at least min_agents")
        for name in ("epsilon_start", "epsilon_end", "epsilon_fraction", "leave_probability",
                     "enter_probability"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        for name in ("encoder_hidden", "utility_hidden", "model_hidden"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GPLConfig:
        """A config from a plan's table; unknown keys are an error naming them."""
        return from_table(cls, values, "gpl")

    def as_dict(self) -> dict[str, Any]:
        """JSON-able, as kept in the version's metadata."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def epsilon(self, done: int, budget: int) -> float:
        """ε after ``done`` of ``budget`` (env steps or episodes)."""
        span = max(1.0, self.epsilon_fraction * budget)
        frac = min(1.0, done / span)
        return self.epsilon_start + frac * (self.epsilon_end - self.epsilon_start)


def gpl_spec(input_shape: Sequence[int], action_count: int, config: GPLConfig) -> dict[str, Any]:
    """The ``coexist.network/1`` spec of a GPL network reading each agent's task view."""
    return {"format": SPEC_FORMAT, "input_shape": [int(d) for d in input_shape], "activation": "relu",
            "networks": {"q": {"architecture": "gpl", "hidden": list(config.encoder_hidden),
                               "output": int(action_count), "type_dim": config.type_dim,
                               "utility_hidden": list(config.utility_hidden),
                               "pair_rank": config.pair_rank, "model_hidden": list(config.model_hidden),
                               "message_dim": config.message_dim}}}


