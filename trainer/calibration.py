"""Calibrating the partner's critic on interaction states, before its impact reward is used.

An interaction policy is paid ``I_t = r^j_t + V^j_g(s_{t+1}) − V^j_g(s_t)`` (``trainer.impact``),
with ``V^j_g`` the critic of the partner's task policy. That critic was fitted on the states its
own task training visited; the interaction scenario brings states it never saw (in the split
kitchen, an ingredient the partner cannot reach, later lying on the shared counter), and there its
values are extrapolation. ``experiments.critic_check`` found a ``bread_carrot`` critic valuing the
handover state 1.9 *below* the unreachable one, and the interaction policy trained on it learnt
not to help.

Calibration is policy evaluation of the same frozen policy π^j_g on those states: record episodes
of the interaction job's own environment with the partner running π^j_g while the learner's agent
(and any other agent) stays still or acts uniformly at random, and fit the value network, for a
few epochs, to the discounted Monte-Carlo returns. The policy network is untouched, so the partner
acts as before, and ``V^j_g`` stays the paper's quantity, estimated where the impact is computed.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from policy_store.networks import NetworkSpec, build_loaded_module
from policy_store.networks.numpy_forward import FastNetwork, sample_action
from trainer import envs
from trainer.config import check_ints, from_table
from trainer.single_agent import NEUTRAL_ACTION
from trainer.views import goal_sampler

HELPERS = ("still", "random")


@dataclass(frozen=True)
class CalibrationConfig:
    """How the partner's critic is calibrated (a plan's ``[interaction].critic_calibration``)."""

    still_episodes: int = 60
    """Episodes with every agent but the partner taking the neutral action."""
    random_episodes: int = 120
    """Episodes with every agent but the partner acting uniformly at random."""
    epochs: int = 4
    """Passes of Adam over the recorded states."""
    learning_rate: float = 3e-4
    """Adam's step size."""
    batch_size: int = 256
    """States per gradient step."""
    gamma: float = 0.99
    """The discount of the returns (the partner's PPO γ)."""

    def __post_init__(self) -> None:
        check_ints(self, "critic_calibration", ("still_episodes", "random_episodes"), low=0)
        if self.still_episodes + self.random_episodes < 1:
            raise ValueError("critic_calibration needs at least one episode")
        check_ints(self, "critic_calibration", ("epochs", "batch_size"))
        if not self.learning_rate > 0 or not 0.0 <= self.gamma <= 1.0:
            raise ValueError("critic_calibration: learning_rate must be positive and gamma in [0, 1]")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CalibrationConfig:
        """A config from a plan table; unknown keys are an error naming them."""
        return from_table(cls, values, "critic_calibration")

    def episodes(self) -> dict[str, int]:
        """Helper kind → episodes to record."""
        return {"still": self.still_episodes, "random": self.random_episodes}


def record_partner_returns(env: Any, partner: str, goal: str, policy: FastNetwork,
                           episodes: Mapping[str, int], seed: int, gamma: float = 0.99,
                           ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """``partner``'s task views and discounted returns over episodes of ``env`` in which it runs
    ``policy`` for ``goal`` and every other agent is still or random (``episodes``: helper kind →
    count); also the partner's completion rate per helper kind."""
    unknown = sorted(set(episodes) - set(HELPERS))
    if unknown:
        raise ValueError(f"unknown helper kind(s) {unknown}; known: {', '.join(HELPERS)}")
    rng = np.random.default_rng([seed, 7])
    draw_goals = goal_sampler({partner: goal})(env)
    views: list[np.ndarray] = []
    returns: list[float] = []
    completion: dict[str, float] = {}
    for k, helper in enumerate(HELPERS):
        count, done = episodes.get(helper, 0), 0
        for ep in range(count):
            obs, _ = env.reset(seed=seed * 1_000_003 + k * 100_003 + ep, options=draw_goals(rng))
            rewards: list[float] = []
            completed = False
            while partner in env.agents:
                # The state the impact reward evaluates the critic on (trainer.impact).
                views.append(np.array(env.task_observation(partner), dtype=np.float32))
                actions = {a: (NEUTRAL_ACTION if helper == "still"
                               else int(rng.integers(env.action_space(a).n)))
                           for a in env.agents if a != partner}
                actions[partner] = sample_action(policy.logits(obs[partner]), rng)[0]
                obs, reward, term, trunc, info = env.step(actions)
                rewards.append(float(reward[partner]))
                completed = completed or bool(info.get(partner, {}).get("completed", False))
                if term[partner] or trunc[partner]:
                    break
            done += completed
            g, backwards = 0.0, []
            for r in reversed(rewards):
                g = r + gamma * g
                backwards.append(g)
            returns += backwards[::-1]
        if count:
            completion[helper] = done / count
    return np.asarray(views, dtype=np.float32), np.asarray(returns, dtype=np.float32), completion


def fit_value(spec: NetworkSpec, tensors: Mapping[str, np.ndarray], views: np.ndarray, returns: np.ndarray,
              *, epochs: int = 4, learning_rate: float = 3e-4, batch_size: int = 256, seed: int = 0
              ) -> tuple[FastNetwork, list[float]]:
    """The policy with its value network fitted to ``returns`` (mean-square error, Adam); the
    policy network and ``tensors`` are untouched. Also the mean loss of each epoch."""
    import torch

    torch.manual_seed(seed)
    # Copies: the built module's parameters are views of the arrays it is given, and Adam
    # updates them in place.
    module = build_loaded_module(spec, {k: np.array(v, copy=True) for k, v in tensors.items()})
    value = module.nets["value"]
    optimizer = torch.optim.Adam(value.parameters(), lr=learning_rate)
    x, y = torch.from_numpy(views), torch.from_numpy(returns)
    losses = []
    for _ in range(epochs):
        order, total = torch.randperm(len(x)), 0.0
        for start in range(0, len(x), batch_size):
            idx = order[start:start + batch_size]
            loss = ((value(x[idx]).squeeze(-1) - y[idx]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(x))
    fitted = {k: v.detach().numpy().copy() for k, v in module.state_dict_for_artifact().items()}
    return FastNetwork(spec, fitted), losses


def calibrate_critic(env_name: str, goal: str, spec: NetworkSpec, tensors: Mapping[str, np.ndarray],
                     options: Mapping[str, Any], config: CalibrationConfig, seed: int,
                     partner: str = "agent_1") -> tuple[FastNetwork, dict[str, Any]]:
    """The partner's task policy with its critic calibrated on the interaction job's env
    (``options``), and what was done: samples, the per-epoch error, the partner's completion."""
    start = time.perf_counter()
    opts = {k: v for k, v in options.items() if k != "goals"}
    opts["n_agents"] = max(int(opts.get("n_agents", 2)), 2)
    env = envs.make(env_name, **opts)
    policy = FastNetwork(spec, dict(tensors))
    views, returns, completion = record_partner_returns(env, partner, goal, policy, config.episodes(),
                                                        seed, config.gamma)
    before = float(np.mean((np.array([policy.value(v) for v in views[::10]]) - returns[::10]) ** 2))
    fitted, losses = fit_value(spec, tensors, views, returns, epochs=config.epochs,
                               learning_rate=config.learning_rate, batch_size=config.batch_size,
                               seed=seed)
    after = float(np.mean((np.array([fitted.value(v) for v in views[::10]]) - returns[::10]) ** 2))
    return fitted, {
        "config": asdict(config),
        "samples": len(views),
        "partner_completion": completion,
        "mse_before": round(before, 4),
        "mse_after": round(after, 4),
        "epoch_mse": [round(v, 4) for v in losses],
        "wall_time_s": round(time.perf_counter() - start, 3),
    }
