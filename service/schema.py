"""The per-step request and response as the engine sees them (protocol-agnostic).

REST and gRPC adapters parse their wire formats into these and encode these back; every check
that does not depend on the wire format (lengths, finiteness, goal names, limits) is the
engine's, so both protocols give the same errors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ArrayLike = Sequence[float] | np.ndarray


@dataclass(frozen=True)
class OtherAgent:
    """Someone present now: the view pairing the focal agent with them, and what we know of their goal.

    Exactly one of ``history`` (their last observations, oldest first, for the GI model), ``goal``
    (known: perfect goal inference) or ``goal_probs`` (the caller's own belief) is given.
    """

    id: str
    observation: ArrayLike
    history: Sequence[ArrayLike] | np.ndarray | None = None
    goal: str | None = None
    goal_probs: Mapping[str, float] | None = None


@dataclass(frozen=True)
class ActRequest:
    """One control step of one focal agent (docs/service.md, "One step")."""

    env: str
    goal: str
    observation: ArrayLike
    others: Sequence[OtherAgent] = ()
    mode: str = "entropy"
    sample: bool = True
    seed: int | None = None
    alias: str | None = None
    versions: Mapping[str, Any] | None = None
    """Exact pins instead of an alias: ``{"task": 3, "interaction": {"goal": 2, ...},
    "goal_inference": 1}``; what is not pinned follows the alias."""
    explain: bool = False


@dataclass(frozen=True)
class OtherResult:
    """Per other agent: the goal distribution used and the blending weight of each goal."""

    id: str
    goal_probs: dict[str, float]
    weights: dict[str, float]


@dataclass(frozen=True)
class ActResponse:
    """The blended distribution, the chosen action, and what produced them."""

    probs: list[float]
    action: int
    task_weight: float
    others: list[OtherResult]
    versions: dict[str, Any]
    task_probs: list[float] | None = None
    interaction_probs: dict[str, dict[str, list[float]]] | None = None
    skipped_goals: list[str] = field(default_factory=list)
    """Goals left out of blending because no interaction policy is registered for them."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON body (explain-only fields omitted when absent)."""
        out: dict[str, Any] = {
            "probs": self.probs,
            "action": self.action,
            "task_weight": self.task_weight,
            "others": [{"id": o.id, "goal_probs": o.goal_probs, "weights": o.weights}
                       for o in self.others],
            "versions": self.versions,
        }
        if self.skipped_goals:
            out["skipped_goals"] = self.skipped_goals
        if self.task_probs is not None:
            out["task_probs"] = self.task_probs
            out["interaction_probs"] = self.interaction_probs
        return out
