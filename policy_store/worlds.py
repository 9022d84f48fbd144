"""The world a policy was trained in: the env options its version's metadata records.

Every trained version records the env options it was trained with (``metadata.env_options``,
e.g. cooking's ``plates_per_agent`` or foraging's ``food_levels``). Whoever plays those policies
— a batch evaluation, the console's live episodes, the demo — plays them in that world, less the
options that say which episode is played (:data:`STAGE_OPTIONS`), which a scenario sets itself.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from policy_store.entities import PolicyVersion
from policy_store.errors import StoreError
from policy_store.store import PolicyStore

STAGE_OPTIONS = frozenset({"n_agents", "goals", "scenario"})
"""Env options that say which episode is played (who is present, with what goals, in which layout)
rather than what world it is played in: a scenario sets them itself, whatever training used."""


def version_world(version: PolicyVersion) -> dict[str, Any]:
    """The env options ``version`` was trained with (``metadata.env_options``), less the
    :data:`STAGE_OPTIONS` a scenario sets itself: the world it plays in."""
    options = version.metadata.get("env_options")
    return {k: v for k, v in (options if isinstance(options, dict) else {}).items() if k not in STAGE_OPTIONS}


def trained_options(store: PolicyStore, env: str, goals: Sequence[str], alias: str = "production",
                    given: dict[str, Any] | None = None) -> dict[str, Any]:
    """``given`` env options, completed with the world the task policies of ``goals`` were trained in.

    Every task policy records the env options it was trained with (``metadata.env_options``,
    e.g. cooking's ``plates_per_agent``). Those that are not :data:`STAGE_OPTIONS` and that
    ``given`` does not set are added. Task policies not in the store are passed over (whoever
    loads them names them). Raises ``ValueError`` when two of them were trained with different
    values of an option that ``given`` does not settle.
    """
    given = dict(given or {})
    seen: dict[str, dict[str, Any]] = {}
    for goal in sorted(set(goals)):
        try:
            version = store.resolve(f"{env}/task/{goal}", alias)
        except StoreError:  # missing or deprecated: reported where it is loaded
            continue
        seen[str(version.ref)] = version_world(version)
    world: dict[str, Any] = {}
    for key in sorted({k for options in seen.values() for k in options} - set(given)):
        values = {ref: options.get(key) for ref, options in seen.items()}
        if len({json.dumps(v, sort_keys=True) for v in values.values()}) > 1:
            told = ", ".join(f"{ref}: {v!r}" for ref, v in values.items())
            raise ValueError(f"the task policies were trained with different {key!r} ({told}; None is "
                             f"the env's default): set {key} in the scenario's env options")
        world[key] = next(iter(values.values()))
    return world | given
