"""What every coexist environment offers beyond PettingZoo's ParallelEnv: goals and the three views.

The framework needs three observation views of one world state (docs/service.md, "The blending rule"):

- the *task* view: what an agent sees for its own task policy;
- the *interaction* view: the focal agent paired with one given other agent, the input of the
  interaction policy that learns how the focal agent's actions help that other agent;
- the *goal-inference* view: what the GI model sees of another agent, its own view stacked over
  its last ``GI_HISTORY`` steps, oldest first.

Simulators and robots call these to build the service's per-step request, so their shapes are
part of the environment's declared interface (``observation_shapes``) and are registered in the
policy store with the environment.

Every environment takes the option ``n_agents`` (agent ``agent_0`` is the focal agent) and
``reset(seed=..., options={"goals": ...})`` (one goal per agent; without it, goals are drawn from
the seeded generator); ``reset`` names each agent's goal in its info, ``infos[agent]["goal"]``.
All randomness comes from the generator ``reset(seed=...)`` seeds. Action 0 is the neutral
action ("stay"): coexist gives it to agents that have no policy in a scenario. ``coexist env check NAME``
tells whether an environment keeps this contract. Observations returned by ``reset``/``step`` may share
memory with the environment's goal-inference history: copy them before modifying them in place.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

GI_HISTORY = 3
"""How many of another agent's last observations the GI model sees (the paper's s_t, s_{t-1}, s_{t-2})."""

VIEWS = ("task", "interaction", "goal_inference")


@dataclass(frozen=True)
class EnvSpec:
    """The declared interface of an environment, as the policy store records it."""

    name: str
    observation_shapes: dict[str, tuple[int, ...]]
    """Per view (``task``, ``interaction``, ``goal_inference``): the shape of one observation."""
    action_count: int
    goals: tuple[str, ...]
    options: dict[str, Any] = field(default_factory=dict)
    max_agents: int = 2
    revision: int = 1
    """Bumped when a change to the environment alters what training learns (its rewards, its
    dynamics). From revision 2 on it is part of every training job's fingerprint, so that versions
    trained on an earlier revision are not taken for this one's; revision 1 leaves fingerprints as
    they were before revisions existed."""

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able form for the store and the API."""
        return {
            "name": self.name,
            "observation_shapes": {k: list(v) for k, v in self.observation_shapes.items()},
            "action_count": self.action_count,
            "goals": list(self.goals),
            "options": dict(self.options),
            "max_agents": self.max_agents,
            "revision": self.revision,
        }


class CoexistEnvMixin:
    """Methods every coexist ParallelEnv provides; each environment implements them.

    ``goals`` lists the environment's goals (named tasks) in a fixed order; goal indices everywhere
    (GI model outputs, interaction policy stacks) follow it.
    """

    goals: tuple[str, ...]
    coexistence_options: ClassVar[dict[str, Any]] = {}
    """Options an episode with other agents present is played with, unless it says otherwise
    (cooking: ``scenario = "interaction"``, each recipe's ingredients laid out across the wall);
    the console's live episodes and ``coexist evaluate`` read it through
    :func:`trainer.envs.coexistence_options` (the paper's scenarios, ``trainer.results``, name
    their options themselves)."""

    def spec(self) -> EnvSpec:
        """The environment's declared interface for these options."""
        raise NotImplementedError

    def task_observation(self, agent: str) -> np.ndarray:
        """The task view of ``agent``: float32, shape ``spec().observation_shapes['task']``."""
        raise NotImplementedError

    def interaction_observation(self, focal: str, other: str) -> np.ndarray:
        """The view pairing ``focal`` with ``other``: shape ``observation_shapes['interaction']``."""
        raise NotImplementedError

    def goal_inference_observation(self, agent: str) -> np.ndarray:
        """``agent``'s task view over its last GI_HISTORY steps, oldest first (shape ``(GI_HISTORY, *task)``).

        At the first steps of an episode the oldest entries repeat the first observation.
        """
        raise NotImplementedError


def construct(cls: type, env_name: str, options: dict[str, Any]) -> Any:
    """``cls(**options)`` after checking the option names against its keyword parameters."""
    import inspect

    known = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]  # type: ignore[misc]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(
            f"unknown {env_name} option(s) {', '.join(map(repr, unknown))}; known: {', '.join(known)}"
        )
    return cls(**options)


def check_int_option(name: str, value: Any, lo: int, hi: int) -> None:
    """An integer option in [lo, hi] (booleans refused), or a ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise ValueError(f"option {name!r} must be an integer in [{lo}, {hi}], got {value!r}")


def check_number_option(name: str, value: Any, lo: float, *, strict: bool = False) -> None:
    """A finite number ≥ lo (> lo when ``strict``), or a ValueError naming it."""
    import math

    ok = (
        not isinstance(value, bool)
        and isinstance(value, int | float | np.number)
        and math.isfinite(float(value))
        and (float(value) > lo if strict else float(value) >= lo)
    )
    if not ok:
        bound = f"> {lo}" if strict else f">= {lo}"
        raise ValueError(f"option {name!r} must be a finite number {bound}, got {value!r}")
