"""Environments by name: the paper's three and any installed plugin, as PettingZoo parallel envs.

Every environment is a ``pettingzoo.ParallelEnv`` that also implements
:class:`trainer.envs.base.CoexistEnvMixin` (the task, interaction and goal-inference views, the
goals, the spec). They are found the way Gymnasium and PettingZoo users expect:

- **by name, through Python entry points** of the group ``coexist.environments``
  (``name = "package.module:factory"``). The built-in ``cooking``, ``particle`` and ``foraging``
  are registered so too, by this project's own ``pyproject.toml``: there is one path, not two.
- **by an explicit ``module:factory``** anywhere a name is accepted (plans, ``coexist env``,
  ``coexist store envs register``, ``coexist evaluate``). The environment's name is then its
  ``spec().name``; once resolved, that name works in this process and in the processes it starts
  (it is carried in ``COEXIST_ENVIRONMENTS``, ``name=module:factory`` pairs separated by commas).

``make(name, **options)`` builds one; ``names()`` lists the installed ones; ``resolve(name)``
gives the name the store records. ``coexist env check NAME`` (:mod:`trainer.env_check`) tells a
plugin's author whether an environment keeps the contract.

This package imports nothing else of the project.
"""

from __future__ import annotations

import importlib
import os
from functools import cache, lru_cache
from importlib import metadata
from typing import Any

from trainer.envs.base import GI_HISTORY, VIEWS, CoexistEnvMixin, EnvSpec

ENTRY_POINT_GROUP = "coexist.environments"
CARRIED = "COEXIST_ENVIRONMENTS"


class UnknownEnvironmentError(ValueError):
    """Raised for an environment name that no installed plugin registers, or an ambiguous one."""


@lru_cache(maxsize=1)
def _installed() -> dict[str, dict[str, str]]:
    """name -> {"module:factory": the distribution registering it}, for every installed plugin
    (one entry per distinct target: the same target seen twice is one registration)."""
    found: dict[str, dict[str, str]] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, {}).setdefault(
            ep.value, ep.dist.name if ep.dist else "an unknown distribution")
    return found


def refresh() -> None:
    """Forget the entry points read so far (after installing a plugin in this process)."""
    _installed.cache_clear()
    _coexistence_options.cache_clear()


def _carried() -> dict[str, str]:
    pairs = (p.split("=", 1) for p in os.environ.get(CARRIED, "").split(",") if "=" in p)
    return {name.strip(): target.strip() for name, target in pairs}


def names() -> tuple[str, ...]:
    """The installed environment names, sorted (the built-ins among them)."""
    return tuple(sorted(set(_installed()) | set(_carried())))


def _target(name: str) -> str:
    """The "module:factory" that builds ``name``."""
    if ":" in name:
        return name
    carried = _carried()
    if name in carried:
        return carried[name]
    targets = _installed().get(name)
    if not targets:
        known = ", ".join(names()) or "none"
        raise UnknownEnvironmentError(
            f"unknown environment {name!r}; installed: {known} (a plugin registers one under the "
            f"entry point group {ENTRY_POINT_GROUP!r}, or name it as module:factory)")
    if len(targets) > 1:
        claims = "; ".join(f"{target} (from {dist})" for target, dist in targets.items())
        raise UnknownEnvironmentError(
            f"environment {name!r} is registered by more than one plugin: {claims}; "
            "uninstall one, or name the one you mean as module:factory")
    return next(iter(targets))


def factory(name: str) -> Any:
    """The callable that builds environment ``name`` (a registered name or ``module:factory``)."""
    target = _target(name)
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise UnknownEnvironmentError(f"{target!r} is not of the form module:factory")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):  # the plugin's own module, not a dependency
            raise UnknownEnvironmentError(f"environment {name!r}: no module {module_name!r}") from None
        raise
    try:
        return getattr(module, attr)
    except AttributeError:
        raise UnknownEnvironmentError(f"environment {name!r}: {module_name} has no {attr!r}") from None


def make(name: str, **options: Any) -> Any:
    """Build environment ``name`` (a registered name or ``module:factory``) with ``options``."""
    env = factory(name)(**options)
    if ":" in name:
        _carry(env, name)
    return env


def coexistence_options(name: str) -> dict[str, Any]:
    """The options environment ``name`` plays an episode with others in (its class's
    ``coexistence_options``; empty for most). Read from one env built per name and process."""
    return dict(_coexistence_options(name))


@cache
def _coexistence_options(name: str) -> dict[str, Any]:
    return dict(getattr(make(name), "coexistence_options", {}))


def resolve(name: str) -> str:
    """The name the store records for ``name``: itself, or the ``spec().name`` of a
    ``module:factory`` (which from then on resolves in this process and its children)."""
    if ":" not in name:
        _target(name)  # unknown or ambiguous names fail here
        return name
    return str(make(name).spec().name)


def _carry(env: Any, target: str) -> None:
    spec = getattr(env, "spec", None)
    if not callable(spec):
        return
    try:
        spec_name = str(spec().name)
    except Exception:  # a broken plugin: `coexist env check` says what is wrong
        return
    carried = _carried()
    if carried.get(spec_name) != target and spec_name not in _installed():
        carried[spec_name] = target
        os.environ[CARRIED] = ",".join(f"{k}={v}" for k, v in sorted(carried.items()))


__all__ = ["ENTRY_POINT_GROUP", "GI_HISTORY", "VIEWS", "CoexistEnvMixin", "EnvSpec",
           "UnknownEnvironmentError", "coexistence_options", "factory", "make", "names", "refresh",
           "resolve"]
