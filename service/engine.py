"""The inference engine: resolve aliases, load policies on demand, blend — protocol-agnostic.

One request is one focal agent's control step (:class:`service.schema.ActRequest`). The engine

1. checks it against the environment's declared interface (shapes, goals, limits);
2. resolves the task policy of the focal agent's goal, the interaction policies of every goal and,
   when some other agent sends a history, the goal-inference model — through an alias (default
   ``production``) or exact pins;
3. evaluates all interaction policies as one stacked forward (every goal × every other agent);
4. blends with :mod:`service.blending` and picks an action.

Loaded policies live in an LRU cache bounded by bytes. A background poller re-reads the alias
table every ``reload_interval_s``; when an alias moved, the new version is loaded (and the stack
rebuilt) first and swapped in after, so requests in flight finish on what they started with and
none fails. Replicas sharing a PostgreSQL store each poll it, so all follow within the interval.

The request checks are in :mod:`service.checks`, the tensor work and blending in
:mod:`service.steps`; what stays here (about 560 lines) is resolution, the cache and the poller,
which share the engine's lock and its alias table.
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from policy_store import errors as store_errors
from policy_store.entities import Environment, PolicyId, PolicyKind, check_name
from policy_store.networks.backends import Stack, make_stack, resolve_backend
from policy_store.store import LoadedPolicy, PolicyStore
from service import steps
from service.blending import Mode
from service.checks import (
    MODES,
    EnvInfo,
    beliefs,
    check_alias,
    check_ids,
    check_mode,
    check_pins,
    check_vector,
    interaction_views,
)
from service.config import ServiceSettings
from service.errors import (
    InvalidRequestError,
    NotFoundError,
    ServiceError,
    UnavailableError,
    from_store_error,
)
from service.schema import ActRequest, ActResponse

log = logging.getLogger("coexist.engine")


class StoreNeeded(Exception):
    """A step that needs the store (a lookup or a load): :meth:`Engine.act_cached` does not do it."""


MAX_FOLLOWED_ALIASES = 4096
"""Most (policy, alias) pairs the engine follows; what requests name beyond it is forgotten first."""
_MISSING = object()  # an alias (or policy) that does not exist — cached too, and re-polled
_DEPRECATED = object()  # an alias pointing at a deprecated version


@dataclass
class EngineStats:
    """Counters for /metrics."""

    requests: int = 0
    errors: int = 0
    cache_hits: int = 0
    cache_misses: int = 0
    loads: int = 0
    evictions: int = 0
    reloads: int = 0
    refused_moves: int = 0
    """Alias moves onto a version that did not load (its artifact failed verification, or the
    store was unreachable): the alias kept serving the version before, and the move is retried."""
    poll_failures: int = 0
    last_poll_ok: float = 0.0
    store_reachable: bool = True
    batches: int = 0
    """Dynamic batches run (``service.batching``): flushes that answered at least one step."""
    batched_steps: int = 0
    """Steps those batches answered."""
    by_mode: dict[str, int] = field(default_factory=dict)


class ByteLRU:
    """An LRU mapping bounded by the bytes of its values (thread-safe)."""

    def __init__(self, budget: int, stats: EngineStats) -> None:
        self.budget, self.stats = budget, stats
        self._items: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.nbytes = 0

    def get(self, key: Any) -> Any:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.stats.cache_misses += 1
                return None
            self._items.move_to_end(key)
            self.stats.cache_hits += 1
            return item[0]

    def put(self, key: Any, value: Any, nbytes: int) -> None:
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self.nbytes -= old[1]
            self._items[key] = (value, nbytes)
            self.nbytes += nbytes
            while self.nbytes > self.budget and len(self._items) > 1:
                _, (_, size) = self._items.popitem(last=False)
                self.nbytes -= size
                self.stats.evictions += 1

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True)
class _InteractionSet:
    """The interaction policies of one environment under one alias/pins, stacked."""

    stack: Stack | None
    goal_index: np.ndarray
    """Indices (in the environment's goal order) of the goals the stack covers, in stack order."""
    refs: dict[str, str]
    skipped: list[str]
    goals: tuple[str, ...] = ()
    """The covered goals' names, in stack order."""
    all_goals: bool = False
    """Whether the stack covers every goal of the environment in its order (no column picking)."""


class Engine:
    """Serves blended action distributions from the policies of a store."""

    def __init__(self, store: PolicyStore, settings: ServiceSettings | None = None) -> None:
        self.store = store
        self.settings = settings or ServiceSettings()
        # What runs the stacked forwards (policy_store/networks/backends.py): "torch" or "onnxruntime", once.
        self.backend = resolve_backend(self.settings.backend)
        self.stats = EngineStats()
        self._cache = ByteLRU(self.settings.cache_bytes, self.stats)
        self._envs: dict[str, Environment] = {}
        self._infos: dict[str, EnvInfo] = {}
        self._aliases_ok: set[str] = set()  # alias names already checked (a request names one)
        self._aliases: dict[tuple[str, str], Any] = {}
        self._local = threading.local()  # no_store: act_cached is running in this thread
        self._refused: dict[tuple[str, str], int] = {}  # alias → a target it moved to that fails to load
        # (env, alias) → the interaction refs it resolves to; cleared whenever an alias moves.
        self._interaction_refs: dict[tuple[str, str], tuple[dict[str, str], list[str]]] = {}
        self._resolve_lock = threading.Lock()
        self._rng = random.Random()
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self.on_reload: Callable[[str, str, Any, Any], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start following alias moves (hot reload)."""
        if self._poller is None:
            self._stop.clear()
            self._poller = threading.Thread(target=self._poll_loop, name="coexist-reload",
                                            daemon=True)
            self._poller.start()

    def stop(self) -> None:
        """Stop the poller (requests keep working on what is loaded)."""
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)
            self._poller = None

    def ready(self) -> tuple[bool, str]:
        """Whether the engine can serve: the store answered the last poll (or the first call)."""
        if self.stats.store_reachable:
            return True, "ready"
        return False, "degraded: the store is unreachable; serving policies already loaded"

    @property
    def loaded_bytes(self) -> int:
        """Bytes of policies held in the cache."""
        return self._cache.nbytes

    @property
    def loaded_items(self) -> int:
        """Entries in the cache."""
        return len(self._cache)

    # -- requests ----------------------------------------------------------------------------

    def act(self, request: ActRequest) -> ActResponse:
        """Answer one control step; ServiceError subclasses for anything wrong."""
        self.stats.requests += 1
        try:
            step = self.prepare(request)
        except ServiceError:
            self.stats.errors += 1
            raise
        return self._finish_many([step])[0]

    def act_cached(self, request: ActRequest) -> ActResponse | None:
        """:meth:`act` when the step needs nothing from the store (every environment, alias and
        policy it reads is loaded), else None — for the event loop, which must never wait on the
        database: the caller then runs :meth:`act` off the loop (``service.offloop``)."""
        self._local.no_store = True
        try:
            return self.act(request)
        except StoreNeeded:
            self.stats.requests -= 1  # the act that follows counts it
            return None
        finally:
            self._local.no_store = False

    def act_many(self, requests: Sequence[ActRequest], *, cached: bool = False
                 ) -> list[ActResponse | ServiceError | None]:
        """Independent steps answered together: one stacked forward per network they share.

        Each item gets its own answer or its own error (a bad request fails only itself). With
        ``cached``, a step that needs the store is not answered: its item is None, for the
        caller to run with :meth:`act` off the event loop (as :meth:`act_cached`)."""
        out: list[ActResponse | ServiceError | None] = [None] * len(requests)
        ready: list[tuple[int, steps.Step]] = []
        self._local.no_store = cached
        try:
            for i, req in enumerate(requests):
                try:
                    ready.append((i, self.prepare(req)))
                    self.stats.requests += 1
                except StoreNeeded:
                    pass
                except ServiceError as exc:
                    self.stats.requests += 1
                    self.stats.errors += 1
                    out[i] = exc
        finally:
            self._local.no_store = False
        prepared = [step for _, step in ready]
        for (i, _), answer in zip(ready, self._finish_many(prepared), strict=True):
            out[i] = answer
        return out

    def _store_allowed(self) -> None:
        if getattr(self._local, "no_store", False):
            raise StoreNeeded

    def act_batch(self, requests: Sequence[ActRequest]) -> list[ActResponse]:
        """Answer many steps in order, their networks run once for all; a bad item fails the
        whole batch, naming its index."""
        if len(requests) > self.settings.max_batch:
            raise InvalidRequestError(
                f"a batch holds at most {self.settings.max_batch} requests, got {len(requests)}",
                "requests")
        prepared = []
        for i, req in enumerate(requests):
            self.stats.requests += 1
            try:
                prepared.append(self.prepare(req))
            except ServiceError as exc:
                self.stats.errors += 1
                where = f"requests[{i}]" + (f".{exc.field}" if exc.field else "")
                raise type(exc)(f"requests[{i}]: {exc.message}", where) from None
        return self._finish_many(prepared)

    def _finish_many(self, prepared: list[steps.Step]) -> list[ActResponse]:
        answers = steps.finish_many(prepared, steps.forward(prepared), self._rng)
        for step in prepared:
            self.stats.by_mode[step.mode.value] = self.stats.by_mode.get(step.mode.value, 0) + 1
        return answers

    def prepare(self, req: ActRequest) -> steps.Step:
        """Check one request against its environment and resolve (and load) what it needs."""
        env = self.environment(req.env)
        info = self._info(env)
        mode = MODES.get(req.mode) if isinstance(req.mode, str) else None
        if mode is None:
            mode = check_mode(req.mode)
        goals = info.goals
        if not isinstance(req.goal, str) or req.goal not in info.index:
            raise InvalidRequestError(
                f"unknown goal {req.goal!r} for {env.name}; known: {', '.join(goals)}", "goal")
        obs = check_vector(req.observation, info.task_shape, "observation")
        others = req.others if isinstance(req.others, list | tuple) else list(req.others)
        if len(others) > self.settings.max_others:
            raise InvalidRequestError(
                f"at most {self.settings.max_others} other agents per request, got {len(others)}",
                "others")
        check_ids(others)
        seed = req.seed
        if seed is not None and (type(seed) is not int or not 0 <= seed < 2**63):  # checked greedy too
            raise InvalidRequestError("seed must be a non-negative 63-bit integer", "seed")
        alias = self._alias(req.alias or self.settings.default_alias)
        pins = check_pins(req.versions, goals)

        task_ref = self._ref(PolicyId(env.name, PolicyKind.TASK, req.goal), alias, pins.get("task"),
                             "versions.task" if "task" in pins else "goal")
        task = self._single(task_ref, "policy")
        versions: dict[str, Any] = {"task": task_ref}

        goal_probs, inferred, histories = beliefs(info, others)
        gi = None
        if inferred:
            gi_ref = self._ref(PolicyId(env.name, PolicyKind.GOAL_INFERENCE, ""), alias,
                               pins.get("goal_inference"),
                               "versions.goal_inference" if "goal_inference" in pins else "alias")
            gi = self._single(gi_ref, "goal")
            versions["goal_inference"] = gi_ref

        iset = None
        skipped: list[str] = []
        if others and mode is not Mode.TASK:
            iset = self._interaction_set(env, alias, pins)
            versions["interaction"] = iset.refs
            skipped = iset.skipped
        return steps.Step(request=req, goals=goals, actions=info.action_count, mode=mode,
                          others=others, task=task, observation=obs[None], goal_probs=goal_probs,
                          inferred=inferred, gi=gi, histories=histories if gi is not None else None,
                          interaction=iset, views=interaction_views(info, others), versions=versions,
                          skipped=skipped)

    # -- resolution and loading --------------------------------------------------------------

    def environment(self, name: str) -> Environment:
        """The declared interface of an environment (cached: declarations never change)."""
        env = self._envs.get(name)
        if env is None:
            if not isinstance(name, str) or not name:
                raise InvalidRequestError("env must be a non-empty string", "env")
            try:
                check_name(name, "env")
            except store_errors.InvalidInputError as exc:
                raise InvalidRequestError(str(exc), "env") from None
            try:
                self._store_allowed()
                env = self.store.get_environment(name)
            except store_errors.StoreError as exc:
                self._note_store_error(exc)
                raise from_store_error(exc, "env") from None
            self._envs[name] = env
        return env

    def _info(self, env: Environment) -> EnvInfo:
        info = self._infos.get(env.name)
        if info is None:
            info = self._infos[env.name] = EnvInfo.of(env)
        return info

    def _alias(self, value: str) -> str:
        if value in self._aliases_ok:
            return value
        checked = check_alias(value)
        if len(self._aliases_ok) < 1024:
            self._aliases_ok.add(checked)
        return checked

    def _ref(self, pid: PolicyId, alias: str, pin: int | None, field_name: str) -> str:
        if pin is not None:
            return f"{pid.name}@{pin}"
        key = (pid.name, alias)
        number = self._aliases.get(key)
        if number is None:
            number = self._resolve_now(pid, alias)
            self._remember_alias(key, number)
        if number is _MISSING:
            raise NotFoundError(f"no version of {pid.name} under alias {alias!r}", field_name)
        if number is _DEPRECATED:
            raise from_store_error(store_errors.DeprecatedVersionError(
                f"alias {pid.name}:{alias} points at a deprecated version"), field_name)
        return f"{pid.name}@{number}"

    def _remember_alias(self, key: tuple[str, str], number: Any) -> None:
        """Keep what ``key`` resolves to, for the poller to follow. Bounded: every alias name a
        request names would otherwise stay for good (and be polled); past the bound the oldest
        unknown names go first, then the oldest of the rest (they resolve again when next asked)."""
        if len(self._aliases) >= MAX_FOLLOWED_ALIASES:
            stale = next((k for k, v in list(self._aliases.items()) if v is _MISSING), None)
            self._aliases.pop(stale if stale is not None else next(iter(self._aliases)), None)
        self._aliases[key] = number

    def _resolve_now(self, pid: PolicyId, alias: str) -> Any:
        try:
            self._store_allowed()
            return self.store.resolve(pid, alias).number
        except store_errors.NotFoundError:
            return _MISSING
        except store_errors.DeprecatedVersionError:
            return _DEPRECATED
        except store_errors.StoreError as exc:
            self._note_store_error(exc)
            raise from_store_error(exc) from None

    def _loaded(self, ref: str) -> LoadedPolicy:
        key = ("weights", ref)
        loaded = self._cache.get(key)
        if loaded is None:
            try:
                self._store_allowed()
                loaded = self.store.load(ref)
            except store_errors.NotFoundError as exc:
                raise NotFoundError(str(exc), "versions") from None
            except store_errors.StoreError as exc:
                self._note_store_error(exc)
                raise from_store_error(exc) from None
            self.stats.loads += 1
            self._cache.put(key, loaded, sum(t.nbytes for t in loaded.tensors.values()))
        return loaded

    def _single(self, ref: str, head: str) -> Stack:
        key = ("single", ref, head)
        stack = self._cache.get(key)
        if stack is None:
            loaded = self._loaded(ref)
            stack = make_stack(loaded.spec, [loaded.tensors], head, self.backend,
                               self.settings.torch_threads)
            self._cache.put(key, stack, stack.nbytes)
        return stack

    def _interaction_set(self, env: Environment, alias: str, pins: dict[str, Any]
                         ) -> _InteractionSet:
        pinned: dict[str, int] = pins.get("interaction", {})
        memo = None if pinned else self._interaction_refs.get((env.name, alias))
        if memo is not None:
            refs, skipped = memo
        else:
            refs, skipped = {}, []
            for goal in env.goals:
                try:
                    refs[goal] = self._ref(PolicyId(env.name, PolicyKind.INTERACTION, goal), alias,
                                           pinned.get(goal), f"versions.interaction.{goal}")
                except NotFoundError:
                    if goal in pinned:
                        raise
                    skipped.append(goal)
            if refs and not pinned:
                self._interaction_refs[(env.name, alias)] = (refs, skipped)
        if not refs:
            raise NotFoundError(
                f"no interaction policies of {env.name} under alias {alias!r}: register them, "
                "or use mode 'task'", "alias")
        key = ("interaction", tuple(refs.values()))
        iset = self._cache.get(key)
        if iset is None:
            loaded = [self._loaded(r) for r in refs.values()]
            specs = {json_key(lp.spec.to_json()) for lp in loaded}
            if len(specs) != 1:
                # Different architectures cannot share one stack: group them would be the next
                # step; until then, say so rather than serve something slower silently.
                raise UnavailableError(
                    f"the interaction policies of {env.name} under {alias!r} do not share one "
                    "network spec; they cannot be stacked", "alias")
            stack = make_stack(loaded[0].spec, [lp.tensors for lp in loaded], "policy",
                               self.backend, self.settings.torch_threads)
            index = np.array([env.goals.index(g) for g in refs], dtype=np.int64)
            iset = _InteractionSet(stack, index, refs, skipped, goals=tuple(refs),
                                   all_goals=tuple(refs) == tuple(env.goals))
            self._cache.put(key, iset, stack.nbytes)
        return iset

    # -- hot reload --------------------------------------------------------------------------

    def _poll_loop(self) -> None:
        while not self._stop.wait(self.settings.reload_interval_s):
            try:
                self.poll_once()
            except Exception:  # the poller must survive anything; the next round retries
                log.exception("alias poll failed")

    def poll_once(self) -> int:
        """Re-read the alias table; load what moved, then swap it in. Returns how many moved."""
        try:
            table = self.store.list_aliases()
        except store_errors.StoreError as exc:
            self.stats.poll_failures += 1
            if self.stats.store_reachable:  # one line when it goes, one when it is back
                log.warning("the store is unreachable: serving the policies already loaded until it "
                            "is back (%s: %s)", type(exc).__name__, exc)
            self._note_store_error(exc)
            return 0
        if not self.stats.store_reachable:
            log.warning("the store is reachable again")
        self.stats.store_reachable = True
        self.stats.last_poll_ok = time.time()
        current = {(a.policy.name, a.name): (_DEPRECATED if a.version_deprecated else a.version)
                   for a in table}
        moved = {key: current.get(key, _MISSING) for key, old in list(self._aliases.items())
                 if current.get(key, _MISSING) != old}
        if not moved:
            return 0
        for key, number in list(moved.items()):
            if not isinstance(number, int):
                continue
            try:
                self._loaded(f"{key[0]}@{number}")  # load before the swap
                self._refused.pop(key, None)
            except ServiceError as exc:
                if not isinstance(self._aliases.get(key), int):
                    continue  # nothing loaded to keep serving: the alias moves, as it says
                # Keep serving the version that works until the new one loads; the next poll tries
                # again. One warning per target, not one per poll.
                del moved[key]
                if self._refused.get(key) != number:
                    self._refused[key] = number
                    self.stats.refused_moves += 1
                    log.warning("alias %s:%s moved to %s, which does not load (%s): still serving %s",
                                key[0], key[1], number, exc.message, self._aliases.get(key))
        if not moved:
            return 0
        with self._resolve_lock:
            self._interaction_refs.clear()
            for key, number in moved.items():
                old = self._aliases.get(key)
                self._aliases[key] = number
                self.stats.reloads += 1
                log.info("alias %s:%s moved %s -> %s", key[0], key[1], _show(old), _show(number))
                if self.on_reload is not None:
                    self.on_reload(key[0], key[1], old, number)
        self._prebuild_interaction_sets(moved)
        return len(moved)

    def _prebuild_interaction_sets(self, moved: Mapping[tuple[str, str], Any]) -> None:
        for name, alias in {(n, a) for n, a in moved if "/interaction/" in n}:
            env_name = name.split("/")[0]
            env = self._envs.get(env_name)
            if env is not None:
                with contextlib.suppress(ServiceError):
                    self._interaction_set(env, alias, {})

    def _note_store_error(self, exc: Exception) -> None:
        if isinstance(exc, store_errors.StoreUnavailableError):
            self.stats.store_reachable = False


def json_key(obj: Any) -> str:
    """A canonical string for a JSON-able object (to compare specs)."""
    import json

    return json.dumps(obj, sort_keys=True)


def _show(value: Any) -> str:
    return "missing" if value is _MISSING else "deprecated" if value is _DEPRECATED else str(value)
