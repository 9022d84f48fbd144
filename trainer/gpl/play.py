"""GPL acting: open or fixed-team episodes against baselines (:func:`open_episodes`) and the
evaluation's actor (:class:`GPLActor`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from policy_store.networks.numpy_forward import FastNetwork, sample_actions
from trainer.gpl.config import LEARNER, GPLConfig, State
from trainer.gpl.network import GPLNetwork, zero_slots
from trainer.gpl.world import OpenForaging, teammate_actions

# ---------------------------------------------------------------------------------------------
# Acting (evaluation)


BASELINES = ("random", "task")
"""What acts for the learner in :func:`open_returns` without a network."""


def open_returns(network: GPLNetwork | None, task_policy: FastNetwork, config: GPLConfig, *,
                 env_options: dict[str, Any], episodes: int, seed: int, baseline: str = "random",
                 agents: int | None = None) -> list[float]:
    """The learner's returns (``config``'s reward) over ``episodes`` open episodes: the first part
    of :func:`open_episodes`."""
    return open_episodes(network, task_policy, config, env_options=env_options, episodes=episodes,
                         seed=seed, baseline=baseline, agents=agents)[0]


def open_episodes(network: GPLNetwork | None, task_policy: FastNetwork, config: GPLConfig, *,
                  env_options: dict[str, Any], episodes: int, seed: int, baseline: str = "random",
                  agents: int | None = None, learner_policy: FastNetwork | None = None
                  ) -> tuple[list[float], list[float]]:
    """The learner's returns (``config``'s reward) and the team's food, per episode, over
    ``episodes`` open episodes played side by side, teams coming and going as ``config`` trains
    (with ``agents``: a fixed team of that many, nobody entering or leaving). GPL acts greedily;
    with ``network=None`` the ``baseline`` acts: uniformly random actions, or the teammates' task
    policy (sampled); or ``learner_policy`` (e.g. the joint learner) acts, sampled, from the
    learner's task view."""
    if baseline not in BASELINES:
        raise ValueError(f"baseline must be one of {list(BASELINES)}, got {baseline!r}")
    if agents is not None:
        config = replace(config, max_agents=agents, min_agents=agents, leave_probability=0.0,
                         enter_probability=0.0, turnover="chance")
    worlds = [OpenForaging.for_config(config, env_options, np.random.default_rng([seed, 42, e]))
              for e in range(episodes)]
    rng, team_rng = np.random.default_rng([seed, 41]), np.random.default_rng([seed, 43])
    views = np.zeros((episodes, config.max_agents, *worlds[0].view_shape), dtype=np.float32)
    inputs = np.zeros((episodes, config.max_agents, *worlds[0].input_shape), dtype=np.float32)
    masks = np.zeros((episodes, config.max_agents), dtype=bool)
    for e, w in enumerate(worlds):
        views[e], masks[e] = w.reset(seed * 7_919 + e)
        inputs[e] = w.inputs(views[e])
    gpl = GPLActor(network, episodes, config.max_agents) if network is not None else None
    actions_count = task_policy.spec.networks["policy"].output
    totals, team_food = np.zeros(episodes), np.zeros(episodes)
    live = np.ones(episodes, dtype=bool)
    while live.any():
        rows = [int(e) for e in np.flatnonzero(live)]
        actions = teammate_actions(task_policy, views[rows], masks[rows], team_rng,
                                   learner=gpl is None and learner_policy is None and baseline == "task")
        if gpl is not None:
            actions[:, LEARNER] = gpl.act(rows, inputs[rows], masks[rows])
        elif learner_policy is not None:
            own = sample_actions(learner_policy.forward_many("policy", views[rows, LEARNER]), team_rng)
            actions[:, LEARNER] = own
        elif baseline == "random":
            actions[:, LEARNER] = rng.integers(actions_count, size=len(rows))
        for i, e in enumerate(rows):
            w = worlds[e]
            food, full, terminated, truncated = w.step(actions[i])
            totals[e] += w.reward(config, food, full)
            team_food[e] += food.sum()
            if terminated or truncated:
                live[e] = False
                continue
            entered = w.change_team()
            if gpl is not None and entered:
                gpl.state = zero_slots(gpl.state, e, entered)
            views[e], masks[e] = w.observe(), w.present
            inputs[e] = w.inputs(views[e])
    return [float(v) for v in totals], [float(v) for v in team_food]


class GPLActor:
    """GPL acting greedily for the focal agent of many lockstep episodes at once.

    Each episode is a row with its own agent slots and LSTM states; per step it gets every slot's
    task view and who is present, so agents may come and go between calls.
    """

    def __init__(self, network: GPLNetwork, episodes: int, slots: int) -> None:
        self.network = network
        self.state = network.initial_state(episodes, slots)

    @torch.no_grad()
    def act(self, rows: Sequence[int], views: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Greedy actions for ``rows`` (their views (R, slots, *view), mask (R, slots), slot 0 the
        focal agent); the other rows' states are left as they are."""
        index = list(rows)
        state: State = tuple(s[index] for s in self.state)  # type: ignore[assignment]
        out, new = self.network(torch.as_tensor(views, dtype=torch.float32),
                                torch.as_tensor(mask, dtype=torch.bool), state)
        for s, n in zip(self.state, new, strict=True):
            s[index] = n
        return out.q.argmax(-1).numpy()
