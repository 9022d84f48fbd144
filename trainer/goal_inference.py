"""The goal-inference model (the paper's §3.3): which goal is another agent pursuing?

Episodes of agents running their task policies are recorded goal-labelled: at every step, every
agent's goal-inference view (its task view over its last three steps, ``s_t, s_{t−1}, s_{t−2}``),
its goal, and the step's place in that agent's episode (normalised time ``t / T``). A fully
connected net with a softmax over the goals is fitted with the cross-entropy loss (eq. 4), and its
accuracy on held-out episodes is measured per tenth of normalised episode time — the paper's
Fig. 9, kept in the model's metadata.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
from trainer.config import from_table
from trainer.ppo import init_network
from trainer.single_agent import NEUTRAL_ACTION

TIME_BINS = 10


@dataclass
class GoalDataset:
    """Goal-labelled goal-inference views: one row per agent and step."""

    observations: np.ndarray
    """(N, GI_HISTORY · task view size) float32, flat."""
    goals: np.ndarray
    """(N,) goal index in the environment's goal order."""
    times: np.ndarray
    """(N,) normalised time of the step in its agent's episode, in [0, 1)."""
    episodes: np.ndarray
    """(N,) episode number (train/validation splits keep episodes whole)."""

    def __len__(self) -> int:
        return len(self.goals)


def record_episodes(
    env: Any,
    task_policies: Mapping[str, FastNetwork],
    episodes: int,
    seed: int,
    *,
    stride: int = 1,
    reset_options: Callable[[np.random.Generator], dict[str, Any]] | None = None,
) -> GoalDataset:
    """Run ``episodes`` episodes, every agent acting with its goal's task policy (sampled, as
    they were trained), and record every ``stride``-th step of every agent, goal-labelled."""
    goals = tuple(env.goals)
    rng = np.random.default_rng(seed)
    obs_rows: list[np.ndarray] = []
    goal_rows: list[int] = []
    times: list[float] = []
    episode_ids: list[int] = []
    for episode in range(episodes):
        options = reset_options(rng) if reset_options else None
        obs, infos = env.reset(seed=seed + episode, options=options)
        actors = {a: PolicyActor(task_policies[infos[a]["goal"]], rng)
                  for a in env.agents if infos[a]["goal"] in task_policies}
        per_agent: dict[str, list[np.ndarray]] = {a: [] for a in env.agents}
        labels = {a: goals.index(infos[a]["goal"]) for a in env.agents}
        while env.agents:
            for a in env.agents:
                per_agent[a].append(np.asarray(env.goal_inference_observation(a), dtype=np.float32).ravel())
            actions = {a: actors[a](obs[a]) if a in actors else NEUTRAL_ACTION for a in env.agents}
            obs, _, _, _, _ = env.step(actions)
        for agent, rows in per_agent.items():
            length = len(rows)
            for t in range(0, length, stride):
                obs_rows.append(rows[t])
                goal_rows.append(labels[agent])
                times.append(t / length)
                episode_ids.append(episode)
    return GoalDataset(np.stack(obs_rows), np.asarray(goal_rows, dtype=np.int64),
                       np.asarray(times, dtype=np.float32), np.asarray(episode_ids, dtype=np.int64))


def accuracy_over_time(predicted: np.ndarray, goals: np.ndarray, times: np.ndarray,
                       bins: int = TIME_BINS) -> list[float | None]:
    """Share of correct predictions in each of ``bins`` equal slices of normalised episode time
    (``None`` for an empty slice)."""
    which = np.minimum((times * bins).astype(np.int64), bins - 1)
    out: list[float | None] = []
    for b in range(bins):
        mask = which == b
        out.append(float(np.mean(predicted[mask] == goals[mask])) if mask.any() else None)
    return out


@dataclass(frozen=True)
class GIConfig:
    """How the goal-inference model is fitted."""

    epochs: int = 20
    """Passes over the training episodes."""
    learning_rate: float = 1e-3
    """Adam's learning rate."""
    weight_decay: float = 1e-4
    """L2 regularisation in Adam (as for the policies)."""
    batch_size: int = 256
    """Samples per gradient step."""
    validation_fraction: float = 0.2
    """Share of episodes held out for the accuracy figures."""

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GIConfig:
        """From a plan's table; unknown keys are an error naming them."""
        return from_table(cls, values, "goal_inference")


@dataclass
class GIResult:
    """The fitted model and how well it infers goals."""

    module: Any
    spec: dict[str, Any]
    accuracy_by_time: list[float | None]
    validation_accuracy: float
    chance: float
    loss_curve: list[float] = field(default_factory=list)
    wall_time_s: float = 0.0

    def tensors(self) -> dict[str, np.ndarray]:
        """The weights, named as the artifact format names them."""
        return {k: v.numpy().copy() for k, v in self.module.state_dict_for_artifact().items()}


def _split(dataset: GoalDataset, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    ids = np.unique(dataset.episodes)
    rng = np.random.default_rng(seed)
    held = rng.permutation(ids)[: max(1, round(len(ids) * fraction))] if len(ids) > 1 else ids[:0]
    mask = np.isin(dataset.episodes, held)
    if not mask.any():  # a single episode: nothing to hold out, so it is validated on itself
        return np.arange(len(dataset)), np.arange(len(dataset))
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def train_goal_inference(dataset: GoalDataset, spec: dict[str, Any], config: GIConfig,
                         seed: int) -> GIResult:
    """Fit the GI net with cross-entropy (eq. 4); accuracy per time bin on held-out episodes."""
    parsed = parse_spec(spec)
    if set(parsed.networks) != {"goal"}:
        raise ValueError("a goal-inference spec has exactly one network, 'goal'")
    goal_count = parsed.networks["goal"].output
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        module = init_network(parsed, seed)
        optimizer = torch.optim.Adam(module.parameters(), lr=config.learning_rate,
                                     weight_decay=config.weight_decay)
        generator = torch.Generator().manual_seed(seed)
        train_idx, val_idx = _split(dataset, config.validation_fraction, seed)
        x = torch.from_numpy(dataset.observations)
        y = torch.from_numpy(dataset.goals)
        losses = []
        for _ in range(config.epochs):
            order = torch.from_numpy(train_idx)[torch.randperm(len(train_idx), generator=generator)]
            total, count = 0.0, 0
            for s in range(0, len(order), config.batch_size):
                idx = order[s:s + config.batch_size]
                loss = torch.nn.functional.cross_entropy(module(x[idx])["goal"], y[idx])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(idx)
                count += len(idx)
            losses.append(total / max(count, 1))
        module.eval()
        with torch.no_grad():
            predicted = module(x[torch.from_numpy(val_idx)])["goal"].argmax(-1).numpy()
    finally:
        torch.set_num_threads(threads)
    goals, times = dataset.goals[val_idx], dataset.times[val_idx]
    present = len(np.unique(dataset.goals))
    return GIResult(
        module, parsed.to_json(), accuracy_over_time(predicted, goals, times),
        float(np.mean(predicted == goals)), 1.0 / max(present, 1) if goal_count else 0.0,
        losses, time.perf_counter() - start,
    )
