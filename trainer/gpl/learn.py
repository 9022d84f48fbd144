"""GPL-Q's training (:func:`train_gpl`): parallel open episodes, ε-greedy, Q-learning with a
soft target network, truncated back-propagation through time."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from trainer.gpl.config import LEARNER, GPLConfig, gpl_spec
from trainer.gpl.network import GPLNetwork, joint_q, zero_rows, zero_slots
from trainer.gpl.play import open_returns
from trainer.gpl.world import OpenForaging, teammate_actions

# ---------------------------------------------------------------------------------------------
# Training


@dataclass
class GPLResult:
    """A trained GPL network and how it got there."""

    network: GPLNetwork
    spec: dict[str, Any]
    config: GPLConfig
    returns: list[float] = field(default_factory=list)
    completed: list[bool] = field(default_factory=list)
    team_sizes: list[float] = field(default_factory=list)
    """Mean number of agents present over each episode."""
    updates: list[dict[str, float]] = field(default_factory=list)
    evaluations: list[dict[str, float]] = field(default_factory=list)
    """Greedy evaluations during training (``GPLConfig.eval_every``): env steps, mean return."""
    env_steps: int = 0
    wall_time_s: float = 0.0

    def tensors(self) -> dict[str, np.ndarray]:
        """The weights as the artifact holds them."""
        return {k: v.numpy() for k, v in self.network.state_dict_for_artifact().items()}

    def summary(self, last: int = 100) -> dict[str, float]:
        """Episodes, env steps, wall time, speed; mean return and completion of the last episodes."""
        r, c = self.returns[-last:], self.completed[-last:]
        return {"episodes": len(self.returns), "env_steps": self.env_steps,
                "wall_time_s": round(self.wall_time_s, 3),
                "steps_per_s": round(self.env_steps / max(self.wall_time_s, 1e-9), 1),
                "final_mean_return": float(np.mean(r)) if r else math.nan,
                "final_completion_rate": float(np.mean(c)) if c else math.nan}


ProgressCallback = Callable[[dict[str, float]], None]


@dataclass
class _Window:
    """What the learner saw since its last gradient step."""

    preds: list[Tensor] = field(default_factory=list)
    """Per step, (P,): the joint value of the joint action taken."""
    targets: list[Tensor] = field(default_factory=list)
    """Per step, (P,): its TD target."""
    ces: list[tuple[Tensor, int]] = field(default_factory=list)
    """Per step: the agent model's summed cross-entropy and the teammates it covers."""
    hits: int = 0
    count: int = 0
    steps: int = 0


def train_gpl(task_policy: FastNetwork, config: GPLConfig, *, env_options: dict[str, Any],
              episodes: int = 0, seed: int, progress: ProgressCallback | None = None) -> GPLResult:
    """Train GPL-Q as ``agent_0`` beside teammates running ``task_policy`` (sampled), entering and
    leaving. The budget is ``config.env_steps`` env steps when set, else ``episodes`` finished
    episodes. Deterministic given ``seed``."""
    if config.env_steps == 0 and episodes < 1:
        raise ValueError("a GPL run needs a budget: episodes, or env_steps in its config")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _train(task_policy, config, env_options, episodes, seed, progress)
    finally:
        torch.set_num_threads(threads)


def _train(task_policy: FastNetwork, config: GPLConfig, env_options: dict[str, Any], episodes: int,
           seed: int, progress: ProgressCallback | None) -> GPLResult:
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 31])
    team_rng = np.random.default_rng([seed, 33])
    p, slots = config.parallel_envs, config.max_agents
    worlds = [OpenForaging.for_config(config, env_options, np.random.default_rng([seed, 32, k]))
              for k in range(p)]
    spec = gpl_spec(worlds[0].input_shape, task_policy.spec.networks["policy"].output, config)
    net = GPLNetwork(parse_spec(spec))
    target = copy.deepcopy(net)
    for param in target.parameters():
        param.requires_grad_(False)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    result = GPLResult(net, spec, config)
    by_steps = config.env_steps > 0
    budget = config.env_steps if by_steps else episodes

    def done() -> int:
        return result.env_steps if by_steps else len(result.returns)

    started = 0

    def next_seed() -> int:
        nonlocal started
        started += 1
        return seed * 1_000_003 + started

    views = np.zeros((p, slots, *worlds[0].view_shape), dtype=np.float32)  # the teammates'
    inputs = np.zeros((p, slots, *worlds[0].input_shape), dtype=np.float32)  # the network's
    masks = np.zeros((p, slots), dtype=bool)
    for k, w in enumerate(worlds):
        views[k], masks[k] = w.reset(next_seed())
        inputs[k] = w.inputs(views[k])
    state, tstate = net.initial_state(p, slots), target.initial_state(p, slots)
    ep_return = np.zeros(p)
    ep_agents = np.zeros(p)
    # The previous step's transition per row: its prediction, reward and how it ended.
    prev_pred: Tensor | None = None
    prev_reward = torch.zeros(p)
    prev_end = torch.zeros(p)  # 1: terminal (no bootstrap)
    prev_boot: dict[int, float] = {}  # rows truncated: the bootstrap value of their final state
    window = _Window()
    next_eval = config.eval_every
    start = time.perf_counter()
    while done() < budget:
        if config.time_limit_s and time.perf_counter() - start > config.time_limit_s:
            break
        obs_t = torch.from_numpy(inputs.copy())  # a copy: autograd keeps it, inputs change in place
        mask_t = torch.from_numpy(masks.copy())
        with torch.no_grad():
            tout, tstate = target(obs_t, mask_t, tstate)
            boot = tout.q.max(-1).values
        if prev_pred is not None:
            for row, value in prev_boot.items():
                boot[row] = value
            window.preds.append(prev_pred)
            window.targets.append(prev_reward + config.gamma * (1.0 - prev_end) * boot)
        if window.steps >= config.update_every and window.preds:
            stats = _update(net, target, optimizer, config, window)
            stats["model_accuracy"] = window.hits / max(1, window.count)
            stats["epsilon"] = config.epsilon(done(), budget)
            stats["env_steps"] = float(result.env_steps)
            stats["episodes"] = float(len(result.returns))
            result.updates.append(stats)
            window = _Window()
            state = (state[0].detach(), state[1].detach(), state[2].detach(), state[3].detach())
        out, state = net(obs_t, mask_t, state)
        # Teammates act by their task policies; the learner ε-greedily on its marginal values.
        actions = teammate_actions(task_policy, views, masks, team_rng)
        eps = config.epsilon(done(), budget)
        greedy = out.q.detach().argmax(-1).numpy()
        for k in range(p):
            explore = rng.random() < eps
            actions[k, LEARNER] = int(rng.integers(out.q.shape[-1])) if explore else int(greedy[k])
        actions_t = torch.from_numpy(actions)
        prev_pred = joint_q(out.individual, out.factors, actions_t, mask_t)
        teammates = mask_t.clone()
        teammates[:, LEARNER] = False
        if teammates.any():
            logits = out.model_logits[teammates]
            window.ces.append((nn.functional.cross_entropy(logits, actions_t[teammates], reduction="sum"),
                               int(teammates.sum())))
            window.hits += int((logits.detach().argmax(-1) == actions_t[teammates]).sum())
            window.count += int(teammates.sum())
        reward = np.zeros(p)
        end = np.zeros(p)
        prev_boot = {}
        reset_rows: list[int] = []
        for k, w in enumerate(worlds):
            food, full, terminated, truncated = w.step(actions[k])
            reward[k] = w.reward(config, food, full)
            ep_return[k] += reward[k]
            ep_agents[k] += w.present.sum()
            result.env_steps += 1
            if terminated or truncated:
                if truncated:  # the time limit is not a terminal: bootstrap from the final state
                    final = torch.from_numpy(w.inputs(w.observe())[None])
                    with torch.no_grad():
                        fout, _ = target(final, torch.from_numpy(w.present[None].copy()),
                                         (tstate[0][k:k + 1], tstate[1][k:k + 1],
                                          tstate[2][k:k + 1], tstate[3][k:k + 1]))
                    prev_boot[k] = float(fout.q.max(-1).values[0])
                end[k] = float(terminated)
                result.returns.append(float(ep_return[k]))
                result.completed.append(bool(terminated))
                result.team_sizes.append(float(ep_agents[k] / max(1, w.t)))
                ep_return[k] = ep_agents[k] = 0.0
                views[k], masks[k] = w.reset(next_seed())
                reset_rows.append(k)
            else:
                entered = w.change_team()
                views[k], masks[k] = w.observe(), w.present
                if entered:
                    state = zero_slots(state, k, entered)
                    tstate = zero_slots(tstate, k, entered)
            inputs[k] = w.inputs(views[k])
        state, tstate = zero_rows(state, reset_rows), zero_rows(tstate, reset_rows)
        prev_reward = torch.from_numpy(reward).float()
        prev_end = torch.from_numpy(end).float()
        window.steps += 1
        if config.eval_every and result.env_steps >= next_eval:
            greedy_returns = open_returns(net, task_policy, config, env_options=env_options,
                                          episodes=config.eval_episodes, seed=1_000 + seed)
            result.evaluations.append({"env_steps": float(result.env_steps),
                                       "greedy_return": float(np.mean(greedy_returns))})
            next_eval += config.eval_every
        if progress is not None and window.steps == 1 and len(result.updates) % 25 == 1:
            recent = result.returns[-20:]
            progress({"episodes": float(len(result.returns)), "env_steps": float(result.env_steps),
                      "steps_per_s": result.env_steps / max(time.perf_counter() - start, 1e-9),
                      "mean_return": float(np.mean(recent)) if recent else math.nan})
    result.wall_time_s = time.perf_counter() - start
    if not by_steps:
        result.returns = result.returns[:episodes]
        result.completed = result.completed[:episodes]
        result.team_sizes = result.team_sizes[:episodes]
    net.eval()
    return result


def _update(net: GPLNetwork, target: GPLNetwork, optimizer: torch.optim.Optimizer, config: GPLConfig,
            window: _Window) -> dict[str, float]:
    preds, targets, ces = window.preds, window.targets, window.ces
    pred, goal = torch.cat(preds), torch.cat(targets).detach()
    q_loss = nn.functional.mse_loss(pred, goal)
    model_loss = torch.stack([c for c, _ in ces]).sum() / sum(n for _, n in ces) if ces else torch.zeros(())
    loss = q_loss + config.model_loss_weight * model_loss
    optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), config.max_grad_norm)
    optimizer.step()
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), net.parameters(), strict=True):
            tp.mul_(1.0 - config.target_tau).add_(sp, alpha=config.target_tau)
    return {"q_loss": q_loss.item(), "model_loss": model_loss.item(), "mean_q": pred.detach().mean().item()}


