"""`coexist env check`: does an environment keep the contract coexist trains and serves on?

A check a plugin's author runs before training. Each failure names the method and what was
expected. In order:

1. the factory builds the env, for every agent count from 2 to ``spec().max_agents``;
2. PettingZoo's own ``parallel_api_test`` and ``parallel_seed_test``;
3. the coexist methods exist (``spec``, the three views) and ``goals_for``, where present, gives
   goals of the spec for every agent, at least one agent having some;
4. the spec: the three views declared, ``goal_inference`` shaped ``(GI_HISTORY, *task)``, the
   goals those of ``env.goals`` and distinct, the action count that of every agent's action
   space, JSON-able, and accepted by the store as it stands (registered in a scratch SQLite
   store and read back unchanged);
5. the views, over an episode of random actions: shapes and dtype (float32) as declared, finite,
   deterministic under a seed;
6. the interaction view depends on which other agent is paired;
7. the goal-inference view holds the agent's last ``GI_HISTORY`` task views, oldest first;
8. ``reset(options={"goals": ...})`` accepts every goal an agent can pursue, names each agent's
   goal in its info (``infos[agent]["goal"]``), and refuses a goal the environment does not have.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer import envs
from trainer.envs.base import GI_HISTORY, VIEWS, EnvSpec
from trainer.views import goals_for

STEPS = 25


@dataclass(frozen=True)
class Finding:
    """One check: its name, whether it passed, and what was expected when it did not."""

    check: str
    ok: bool
    detail: str = ""


class _Failed(Exception):
    """A check failed; its message says where and what was expected."""


def _episode(make: Callable[[], Any], seed: int, steps: int = STEPS) -> Iterator[tuple[Any, int]]:
    """A fresh env reset with ``seed`` and stepped with seeded random actions: (env, step)."""
    env = make()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    yield env, 0
    for t in range(1, steps + 1):
        if not env.agents:
            return
        actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
        env.step(actions)
        if not env.agents:
            return
        yield env, t


def _views(env: Any, spec: EnvSpec) -> dict[str, np.ndarray]:
    """Every view of every agent now, keyed 'view(agent[, other])'."""
    out: dict[str, np.ndarray] = {}
    agents = list(env.possible_agents)
    for a in agents:
        out[f"task_observation({a!r})"] = np.asarray(env.task_observation(a))
        out[f"goal_inference_observation({a!r})"] = np.asarray(env.goal_inference_observation(a))
        for b in agents:
            if b != a:
                out[f"interaction_observation({a!r}, {b!r})"] = np.asarray(env.interaction_observation(a, b))
    return out


def _declared(key: str, spec: EnvSpec) -> tuple[int, ...]:
    view = key.split("_observation", 1)[0]
    return tuple(spec.observation_shapes[view])


class Checker:
    """The checks of one environment (a registered name or ``module:factory``) with options."""

    def __init__(self, name: str, options: dict[str, Any] | None = None) -> None:
        self.name, self.options = name, dict(options or {})
        self.findings: list[Finding] = []

    def make(self, **more: Any) -> Any:
        return envs.make(self.name, **{**self.options, **more})

    def _run(self, check: str, fn: Callable[[], str | None]) -> bool:
        try:
            detail = fn() or ""
        except _Failed as exc:
            self.findings.append(Finding(check, False, str(exc)))
            return False
        except envs.UnknownEnvironmentError:
            raise  # not the plugin's fault: a name that finds nothing is bad input
        except Exception as exc:  # a plugin that raises: say where and what
            self.findings.append(Finding(check, False, f"raised {type(exc).__name__}: {exc}"))
            return False
        self.findings.append(Finding(check, True, detail))
        return True

    def run(self) -> list[Finding]:
        """Every check, in order; later ones are skipped once the env cannot be built or lacks
        its methods (they would only repeat the same failure)."""
        self.findings = []
        if not self._run("factory", self._factory):
            return self.findings
        if not self._run("coexist methods", self._methods):
            return self.findings
        if not self._run("spec", self._spec):
            return self.findings
        self._run("pettingzoo parallel_api_test", self._api_test)
        self._run("pettingzoo parallel_seed_test", self._seed_test)
        self._run("agent counts", self._agent_counts)
        self._run("goals_for", self._goals_for_check)
        if self._run("views: shapes, dtype, finite", self._view_shapes):
            self._run("views: deterministic under a seed", self._deterministic)
            self._run("interaction view pairs the agents", self._interaction)
            self._run("goal-inference history, oldest first", self._history)
        self._run("reset with goals", self._reset_goals)
        self._run("spec as the store records it", self._store_roundtrip)
        return self.findings

    # -- the checks ------------------------------------------------------------------------

    def _factory(self) -> str:
        try:
            env = self.make()
        except envs.UnknownEnvironmentError:
            raise
        except Exception as exc:  # the plugin's own code
            raise _Failed(f"the factory raised {type(exc).__name__}: {exc}") from None
        self.env = env
        return type(env).__name__

    def _methods(self) -> None:
        missing = [m for m in ("spec", "task_observation", "interaction_observation",
                               "goal_inference_observation", "reset", "step", "action_space",
                               "observation_space") if not callable(getattr(self.env, m, None))]
        missing += [a for a in ("possible_agents", "goals") if not hasattr(self.env, a)]
        if missing:
            raise _Failed(f"missing {', '.join(missing)}: a coexist environment is a PettingZoo "
                          "ParallelEnv that also implements trainer.envs.base.CoexistEnvMixin")

    def _spec(self) -> str:
        spec = self.env.spec()
        if not isinstance(spec, EnvSpec):
            raise _Failed(f"spec() must return a trainer.envs.base.EnvSpec, got {type(spec).__name__}")
        self.spec = spec
        shapes = spec.observation_shapes
        missing = [v for v in VIEWS if v not in shapes]
        if missing:
            raise _Failed(f"spec().observation_shapes lacks {missing}; expected the views {list(VIEWS)}")
        for view in VIEWS:
            shape = tuple(shapes[view])
            if not shape or not all(isinstance(n, int) and n > 0 for n in shape):
                raise _Failed(f"spec().observation_shapes[{view!r}] must be positive integers, got {shape}")
        gi, task = tuple(shapes["goal_inference"]), tuple(shapes["task"])
        if gi != (GI_HISTORY, *task):
            raise _Failed(f"spec().observation_shapes['goal_inference'] must be (GI_HISTORY, *task) = "
                          f"{(GI_HISTORY, *task)}, got {gi}")
        goals = tuple(spec.goals)
        if not goals or len(set(goals)) != len(goals):
            raise _Failed(f"spec().goals must be distinct and non-empty, got {goals}")
        if goals != tuple(self.env.goals):
            raise _Failed(f"spec().goals {goals} must equal env.goals {tuple(self.env.goals)} (same order)")
        for agent in self.env.possible_agents:
            n = getattr(self.env.action_space(agent), "n", None)
            if n != spec.action_count:
                raise _Failed(f"spec().action_count is {spec.action_count}, but action_space({agent!r}) "
                              f"has {n} actions: expected a Discrete space of that size")
        if spec.max_agents < 2:
            raise _Failed(f"spec().max_agents must be at least 2 (coexistence), got {spec.max_agents}")
        if ":" not in self.name and spec.name != self.name:
            raise _Failed(f"spec().name is {spec.name!r}, but the environment is registered as {self.name!r}")
        try:
            json.dumps(spec.as_dict(), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise _Failed(f"spec().as_dict() must be JSON (the store records it): {exc}") from None
        return f"{spec.name}: {spec.action_count} actions, {len(goals)} goals, " + \
            ", ".join(f"{v} {tuple(shapes[v])}" for v in VIEWS)

    def _api_test(self) -> None:
        from pettingzoo.test import parallel_api_test

        with contextlib.redirect_stdout(io.StringIO()):  # it prints "Passed Parallel API test"
            parallel_api_test(self.make(), num_cycles=STEPS)

    def _seed_test(self) -> None:
        from pettingzoo.test import parallel_seed_test

        with contextlib.redirect_stdout(io.StringIO()):
            parallel_seed_test(lambda: self.make(), num_cycles=STEPS)

    def _agent_counts(self) -> str:
        counts = range(2, self.spec.max_agents + 1)
        for n in counts:
            env = self.make(n_agents=n)
            agents = list(env.possible_agents)
            if agents != [f"agent_{i}" for i in range(n)]:
                raise _Failed(f"with n_agents={n}, possible_agents must be agent_0 … agent_{n - 1}, "
                              f"got {agents}")
        return f"n_agents 2–{self.spec.max_agents}"

    def _goals_for_check(self) -> None:
        every = set(self.spec.goals)
        some = False
        for agent in self.env.possible_agents:
            goals = goals_for(self.env, agent)
            unknown = sorted(set(goals) - every)
            if unknown:
                raise _Failed(f"goals_for({agent!r}) returns {unknown}, which are not goals of the spec")
            some = some or bool(goals)
        if not some:
            raise _Failed("goals_for(agent) is empty for every agent: no task policy could be trained")

    def _view_shapes(self) -> None:
        for env, t in _episode(self.make, seed=0):
            for key, value in _views(env, self.spec).items():
                problem = _view_problem(value, _declared(key, self.spec))
                if problem:
                    raise _Failed(f"{key} at step {t}: {problem}")

    def _deterministic(self) -> None:
        first = [_views(env, self.spec) for env, _ in _episode(self.make, seed=7)]
        second = [_views(env, self.spec) for env, _ in _episode(self.make, seed=7)]
        if len(first) != len(second):
            raise _Failed(f"two episodes with seed 7 and the same actions lasted {len(first)} and "
                          f"{len(second)} steps: reset(seed=...) must decide everything")
        for t, (a, b) in enumerate(zip(first, second, strict=True)):
            for key in a:
                if not np.array_equal(a[key], b[key]):
                    raise _Failed(f"{key} differs at step {t} between two episodes with seed 7 and the "
                                  "same actions: draw randomness only from the generator that "
                                  "reset(seed=...) seeds")

    def _interaction(self) -> str:
        n = max(2, min(3, self.spec.max_agents))

        def make() -> Any:
            return self.make(n_agents=n)

        for env, _ in _episode(make, seed=3):
            agents = list(env.possible_agents)
            focal = agents[0]
            views = [np.asarray(env.interaction_observation(focal, o)) for o in agents[1:]]
            if len(views) > 1 and any(not np.array_equal(views[0], v) for v in views[1:]):
                return f"with {n} agents"
            swapped = np.asarray(env.interaction_observation(agents[1], focal))
            if len(views) == 1 and not np.array_equal(views[0], swapped):
                return "with 2 agents"
        raise _Failed(f"interaction_observation(focal, other) was the same for every other agent over "
                      f"{STEPS} steps with {n} agents: it must encode which other agent is paired")

    def _history(self) -> None:
        past: dict[str, list[np.ndarray]] = {}
        for env, t in _episode(self.make, seed=5):
            for agent in env.possible_agents:
                now = np.asarray(env.task_observation(agent)).copy()
                seen = past.setdefault(agent, [now] * GI_HISTORY)  # the first repeats at the start
                if t > 0:
                    seen.append(now)
                    del seen[0]
                want = np.stack(seen)
                got = np.asarray(env.goal_inference_observation(agent))
                if not np.array_equal(got, want):
                    order = ("newest first" if np.array_equal(got, want[::-1]) else "not the last task views")
                    raise _Failed(f"goal_inference_observation({agent!r}) at step {t} is {order}: expected "
                                  f"the last {GI_HISTORY} task_observation({agent!r}), oldest first, the "
                                  "first repeated at the start of an episode")

    def _reset_goals(self) -> None:
        agents = list(self.env.possible_agents)
        for i, agent in enumerate(agents):
            for goal in goals_for(self.env, agent):
                goals = [goal if j == i else (goals_for(self.env, a) or self.spec.goals)[0]
                         for j, a in enumerate(agents)]
                try:
                    _, infos = self.make().reset(seed=0, options={"goals": goals})
                except Exception as exc:
                    raise _Failed(f"reset(options={{'goals': {goals}}}) raised {type(exc).__name__}: "
                                  f"{exc}; expected every goal that goals_for({agent!r}) lists to be "
                                  "accepted") from None
                told = {a: (infos.get(a) or {}).get("goal") for a in agents}
                if told != dict(zip(agents, goals, strict=True)):
                    raise _Failed(f"reset(options={{'goals': {goals}}}) returned infos whose 'goal' entries "
                                  f"are {told}: each agent's info must name its goal (goal inference "
                                  "labels its data with it)")
        try:
            self.make().reset(seed=0, options={"goals": ["no such goal"] * len(agents)})
        except Exception:
            return
        raise _Failed("reset(options={'goals': ['no such goal', …]}) was accepted: an unknown goal "
                      "must raise")

    def _store_roundtrip(self) -> None:
        from policy_store.store import PolicyStore

        d = self.spec.as_dict()
        with tempfile.TemporaryDirectory() as tmp:
            store = PolicyStore.open(f"sqlite:///{tmp}/check.sqlite", f"{tmp}/artifacts", check_schema=False)
            try:
                store.upgrade()
                try:
                    store.register_environment(d["name"], d["observation_shapes"], d["action_count"],
                                               d["goals"], d["options"], actor="env-check")
                except Exception as exc:
                    raise _Failed(f"the store refuses spec(): {exc}") from None
                back = store.get_environment(d["name"])
            finally:
                store.close()
        recorded = {"observation_shapes": {k: list(v) for k, v in back.observation_shapes.items()},
                    "action_count": back.action_count, "goals": list(back.goals),
                    "options": dict(back.options)}
        declared = {k: d[k] for k in recorded}
        if json.loads(json.dumps(recorded)) != json.loads(json.dumps(declared)):
            raise _Failed(f"the store records {recorded}, not spec()'s {declared}")


def check(name: str, options: dict[str, Any] | None = None) -> list[Finding]:
    """The findings of every check of environment ``name`` (registered, or ``module:factory``)."""
    return Checker(name, options).run()


def _view_problem(value: np.ndarray, want: tuple[int, ...]) -> str | None:
    """What is wrong with one view against its declared shape, or None."""
    if value.shape != want:
        return f"shape {value.shape}, expected {want} (the spec's)"
    if value.dtype != np.float32:
        return f"dtype {value.dtype}, expected float32"
    if not np.isfinite(value).all():
        return "non-finite values"
    return None


class ContractError(ValueError):
    """An environment whose spec the store must not record; the message says why."""


def registrable_spec(name: str) -> dict[str, Any]:
    """The spec of environment ``name`` as the store records it, once its views after a reset
    are what the spec declares: a store never records a spec the env does not produce.
    ContractError (pointing at `coexist env check`) for a plugin that raises, lacks a view or
    produces other shapes; unknown names and missing extras raise as :func:`envs.make` does."""
    hint = f"run `coexist env check {name}`"
    try:
        env = envs.make(name)
    except (ValueError, ImportError):
        raise
    except Exception as exc:  # the plugin's own code
        raise ContractError(f"{name}: the environment's factory raised {type(exc).__name__}: {exc}; "
                            f"{hint}") from None
    try:
        spec = env.spec()
        env.reset(seed=0)
        views = _views(env, spec)
    except Exception as exc:  # a plugin that raises or lacks a view
        raise ContractError(f"{name}: its views could not be read ({type(exc).__name__}: {exc}); "
                            f"{hint}") from None
    for key, value in views.items():
        problem = _view_problem(value, _declared(key, spec))
        if problem:
            raise ContractError(f"{name}: {key}: {problem}; {hint}")
    return dict(spec.as_dict())


__all__ = ["Checker", "ContractError", "Finding", "check", "registrable_spec"]
