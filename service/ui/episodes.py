"""Live episodes kept on the server for the console: create, step, close — bounded and timed out.

The focal agent (``agent_0``) asks the engine for its blended action every step, exactly as a
simulator calling ``/v1/act`` would (methods as in batch evaluation: ``entropy``, ``equal``,
``task``, ``perfect_gi``). The other agents follow their own task policies (the engine in mode
``task``), or act at random when none is registered for their goal.
"""

from __future__ import annotations

import base64
import importlib
import io
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from policy_store.errors import StoreError
from service.engine import Engine
from service.errors import InvalidRequestError, NotFoundError, ServiceError, UnavailableError
from service.schema import ActRequest, ActResponse, OtherAgent

METHODS = {"entropy": "entropy", "equal": "equal", "task": "task", "perfect_gi": "entropy"}
FOCAL = "agent_0"


@dataclass
class LiveEpisode:
    """One running episode and what the page shows of it."""

    id: str
    env_name: str
    env: Any
    goals: dict[str, str]
    method: str
    rng: np.random.Generator
    action_names: tuple[str, ...]
    t: int = 0
    rewards: dict[str, float] = field(default_factory=dict)
    others_random: list[str] = field(default_factory=list)
    last_used: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def done(self) -> bool:
        return not self.env.agents or FOCAL not in self.env.agents


def _action_names(env: Any, count: int) -> tuple[str, ...]:
    module = importlib.import_module(type(env).__module__)
    names = getattr(module, "ACTION_NAMES", None) or getattr(module, "ACTIONS", None)
    if isinstance(names, tuple) and len(names) == count:
        return tuple(str(n) for n in names)
    return tuple(str(i) for i in range(count))


def _png_data_uri(frame: Any) -> str | None:
    if not isinstance(frame, np.ndarray):
        return None
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame.astype(np.uint8)).save(buf, format="PNG", optimize=False)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


class LiveEpisodes:
    """At most ``capacity`` episodes; one idle longer than ``idle_s`` is closed on the next call."""

    def __init__(self, engine: Engine, *, capacity: int = 8, idle_s: float = 300.0) -> None:
        self.engine, self.capacity, self.idle_s = engine, capacity, idle_s
        self._episodes: dict[str, LiveEpisode] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._episodes)

    def _expire(self) -> None:
        now = time.monotonic()
        for key in [k for k, ep in self._episodes.items() if now - ep.last_used > self.idle_s]:
            del self._episodes[key]

    def create(self, env_name: str, n_agents: int, method: str, goals: list[str] | None,
               seed: int) -> tuple[LiveEpisode, dict[str, Any]]:
        """Start an episode; its first state (frame, goals) without a step taken."""
        if method not in METHODS:
            raise InvalidRequestError(f"unknown method {method!r}; known: {', '.join(METHODS)}", "method")
        from trainer import envs

        if env_name not in envs.names():
            raise InvalidRequestError(f"unknown environment {env_name!r}; known: {', '.join(envs.names())}",
                                      "env")
        declared = self.engine.environment(env_name)  # 404 when the store does not know it
        rng = np.random.default_rng(seed)
        goals = self._goals(env_name, declared.goals, n_agents, goals, rng)
        if not self._has_task_policy(env_name, goals[0]):
            raise NotFoundError(f"no {self.engine.settings.default_alias!r} task policy for agent_0's goal "
                                f"{goals[0]!r} in {env_name}: register one, or pick another goal", "goals")
        from policy_store.worlds import trained_options

        options: dict[str, Any] = {"n_agents": n_agents, "goals": goals, "render_mode": "rgb_array"}
        if n_agents > 1:
            options = envs.coexistence_options(env_name) | options
        try:  # in the world the task policies were trained in (cooking: plates per agent)
            options = trained_options(self.engine.store, env_name, goals,
                                      self.engine.settings.default_alias, options)
            env = envs.make(env_name, **options)
            env.reset(seed=seed)
        except ValueError as exc:
            raise InvalidRequestError(str(exc), "n_agents" if "n_agents" in str(exc) else "goals") from None
        episode = LiveEpisode(
            id=secrets.token_urlsafe(12), env_name=env_name, env=env,
            goals=dict(zip(env.possible_agents, goals, strict=True)), method=method, rng=rng,
            action_names=_action_names(env, declared.action_count),
            rewards={a: 0.0 for a in env.possible_agents})
        with self._lock:
            self._expire()
            if len(self._episodes) >= self.capacity:
                raise UnavailableError(f"{self.capacity} live episodes are running already; close one "
                                       f"or wait {self.idle_s:.0f} s for an idle one to time out")
            self._episodes[episode.id] = episode
        return episode, self.state(episode, None, {})

    def _goals(self, env_name: str, known: tuple[str, ...], n_agents: int, goals: list[str] | None,
               rng: np.random.Generator) -> list[str]:
        from trainer import envs

        max_agents = envs.make(env_name).spec().max_agents
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or not 1 <= n_agents <= max_agents:
            raise InvalidRequestError(f"n_agents must be an integer from 1 to {max_agents} for {env_name}",
                                      "n_agents")
        if goals:
            if len(goals) != n_agents:
                raise InvalidRequestError(f"goals names {len(goals)} goal(s) for {n_agents} agent(s)",
                                          "goals")
            bad = [g for g in goals if g not in known]
            if bad:
                raise InvalidRequestError(f"unknown goal {bad[0]!r} for {env_name}", "goals")
            return list(goals)
        sample_env = envs.make(env_name)
        out = []
        for i in range(n_agents):
            allowed = tuple(sample_env.goals_for(f"agent_{i}")) if hasattr(sample_env, "goals_for") else known
            # Prefer goals the store can act on: the focal agent's task policy must exist.
            served = [g for g in allowed if self._has_task_policy(env_name, g)] or list(allowed)
            out.append(str(served[0] if i == 0 else served[int(rng.integers(len(served)))]))
        return out

    def _has_task_policy(self, env_name: str, goal: str) -> bool:
        try:
            self.engine.store.resolve(f"{env_name}/task/{goal}", self.engine.settings.default_alias)
        except StoreError:
            return False
        return True

    def get(self, episode_id: str) -> LiveEpisode:
        with self._lock:
            self._expire()
            episode = self._episodes.get(episode_id)
        if episode is None:
            raise NotFoundError(f"no live episode {episode_id!r} (closed, or idle for over "
                                f"{self.idle_s:.0f} s)", "episode")
        episode.last_used = time.monotonic()
        return episode

    def close(self, episode_id: str) -> None:
        with self._lock:
            if self._episodes.pop(episode_id, None) is None:
                raise NotFoundError(f"no live episode {episode_id!r}", "episode")

    def step(self, episode_id: str) -> dict[str, Any]:
        """One step: the focal agent's blended action, the others' own; the new state."""
        episode = self.get(episode_id)
        with episode.lock:
            if episode.done:
                raise InvalidRequestError("the episode has ended; start a new one", "episode")
            env = episode.env
            answer = self.engine.act(self._request(episode))
            actions = {FOCAL: answer.action}
            for agent in env.agents:
                if agent != FOCAL:
                    actions[agent] = self._other_action(episode, agent)
            _, rewards, _, _, _ = env.step(actions)
            for agent, r in rewards.items():
                episode.rewards[agent] += float(r)
            episode.t += 1
            return self.state(episode, answer, actions)

    def _request(self, episode: LiveEpisode) -> ActRequest:
        env = episode.env
        others = []
        for agent in env.agents:
            if agent == FOCAL:
                continue
            view = env.interaction_observation(FOCAL, agent)
            if episode.method == "perfect_gi":
                others.append(OtherAgent(agent, view, goal=episode.goals[agent]))
            else:
                others.append(OtherAgent(agent, view, history=list(env.goal_inference_observation(agent))))
        return ActRequest(episode.env_name, episode.goals[FOCAL], env.task_observation(FOCAL), others,
                          mode=METHODS[episode.method], sample=True,
                          seed=int(episode.rng.integers(2**62)), explain=False)

    def _other_action(self, episode: LiveEpisode, agent: str) -> int:
        env = episode.env
        if agent not in episode.others_random:
            try:
                answer = self.engine.act(ActRequest(
                    episode.env_name, episode.goals[agent], env.task_observation(agent), mode="task",
                    sample=True, seed=int(episode.rng.integers(2**62))))
                return answer.action
            except ServiceError:
                episode.others_random.append(agent)  # no task policy for that goal: random from now on
        return int(episode.rng.integers(len(episode.action_names)))

    @staticmethod
    def state(episode: LiveEpisode, answer: ActResponse | None, actions: dict[str, int]) -> dict[str, Any]:
        """What the page draws: the frame, actions, weights, goal probabilities, rewards."""
        names = episode.action_names
        out: dict[str, Any] = {
            "id": episode.id, "env": episode.env_name, "method": episode.method, "t": episode.t,
            "done": episode.done, "goals": episode.goals,
            "frame": _png_data_uri(episode.env.render()),
            "actions": {a: names[i] if 0 <= i < len(names) else str(i) for a, i in actions.items()},
            "rewards": {a: round(r, 4) for a, r in episode.rewards.items()},
            "random_agents": list(episode.others_random),
            "action_names": list(names),
        }
        if answer is not None:
            out["task_weight"] = answer.task_weight
            out["probs"] = answer.probs
            out["others"] = [{"id": o.id, "goal": episode.goals.get(o.id), "goal_probs": o.goal_probs,
                              "weights": o.weights} for o in answer.others]
            out["versions"] = answer.versions
        return out
