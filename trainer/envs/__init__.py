"""The paper's three environments as PettingZoo parallel environments.

``make(name, **options)`` builds one; ``names()`` lists them. Each returned env is a
``pettingzoo.ParallelEnv`` that also implements :class:`trainer.envs.base.CoexistEnvMixin`.
"""

from __future__ import annotations

import importlib
from typing import Any

from trainer.envs.base import GI_HISTORY, VIEWS, CoexistEnvMixin, EnvSpec

# name -> "module:factory"; modules are imported on first use so importing this package stays cheap.
_REGISTRY: dict[str, str] = {
    "cooking": "trainer.envs.cooking:env",
    "particle": "trainer.envs.particle:env",
    "foraging": "trainer.envs.foraging:env",
}


class UnknownEnvironmentError(ValueError):
    """Raised for an environment name that is not registered."""


def names() -> tuple[str, ...]:
    """The registered environment names."""
    return tuple(_REGISTRY)


def make(name: str, **options: Any) -> Any:
    """Build environment ``name`` with ``options`` (see each environment's docstring)."""
    try:
        target = _REGISTRY[name]
    except KeyError:
        raise UnknownEnvironmentError(
            f"unknown environment {name!r}; known: {', '.join(_REGISTRY)}"
        ) from None
    module_name, factory = target.split(":")
    module = importlib.import_module(module_name)
    return getattr(module, factory)(**options)


__all__ = ["GI_HISTORY", "VIEWS", "CoexistEnvMixin", "EnvSpec", "UnknownEnvironmentError", "make", "names"]
