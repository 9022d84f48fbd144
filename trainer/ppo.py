"""PPO as the paper trains every policy (§3.1, §3.5, Table 1): clipped objective, GAE, an entropy
bonus annealed from 0.1 to 0.001, Adam with weight decay, separate policy and value networks.

The loop reads top to bottom: :class:`PPOConfig` (Table 1), :func:`compute_gae`, :func:`ppo_loss`,
then :func:`train`, which alternates :func:`collect_rollout` (numpy forward,
``policy_store.networks.numpy_forward``) and :func:`update` (torch, minibatches). The learner
sees any :class:`LearnerEnv` — one agent's view of a coexist environment (``trainer.single_agent``)
with its own reward: the task reward, the impact reward (``trainer.impact``) or the sum of all
agents' rewards (``trainer.joint``).

Choices where the paper is silent or ambiguous (also in ``docs/training.md``):

- *Annealing steps 4000* count **episodes** by default (``entropy_anneal_unit``): the budgets are
  given in episodes (cooking 6000), and counted in env steps 4000 would be two rollouts, counted in
  updates more than any budget runs. Annealing is linear.
- *Rollout T = 2048, buffer 4000*: a rollout collects at least T steps and then finishes the episode
  in flight, so updates see whole episodes; the buffer (4000) caps it — an episode still running at
  4000 steps is cut there and its last state's value bootstraps the return.
- *c2 = 0.01* is the constant entropy coefficient used when annealing is off
  (``entropy_anneal_steps = 0``); with annealing the schedule replaces it.
- Time-limit truncation is not termination: a truncated step's reward gets ``γ·V(s_T)`` added, the
  critic's estimate of what the cut-off future was worth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, Protocol

import numpy as np
import torch
from torch import nn

from policy_store.networks import NetworkSpec, build_module, parse_spec
from policy_store.networks.numpy_forward import FastNetwork, sample_action
from trainer.checkpoint import (
    Checkpoint,
    history_to_json,
    random_streams,
    reset_as_saved,
    resume_run,
    run_tensors,
)
from trainer.config import from_table
from trainer.sparse_conv import GridForward

if TYPE_CHECKING:
    from trainer.restarts import RestartRule

AnnealUnit = Literal["episodes", "env_steps", "updates"]


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; defaults are the paper's Table 1."""

    gamma: float = 0.99
    """γ, discount factor."""
    gae_lambda: float = 0.95
    """λ, the GAE parameter."""
    clip_coef: float = 0.2
    """ε, the clipping parameter of the probability ratio."""
    update_epochs: int = 10
    """K, epochs over the rollout per PPO update."""
    rollout_steps: int = 2048
    """T, at least this many env steps per rollout (then the episode in flight is finished)."""
    buffer_size: int = 4000
    """The experience buffer's capacity: a rollout never holds more steps than this."""
    num_envs: int = 1
    """N, actors (parallel environments); the paper uses one and so does this implementation."""
    learning_rate: float = 3e-4
    """α, Adam's learning rate."""
    value_coef: float = 0.25
    """c1, weight of the value-function loss."""
    entropy_start: float = 0.1
    """Initial entropy coefficient of the annealed schedule."""
    entropy_end: float = 0.001
    """Final entropy coefficient of the annealed schedule."""
    entropy_anneal_steps: int = 4000
    """Length of the linear entropy annealing, in ``entropy_anneal_unit``; 0 turns annealing off."""
    entropy_anneal_unit: AnnealUnit = "episodes"
    """What ``entropy_anneal_steps`` counts: episodes, env_steps or updates."""
    entropy_coef: float = 0.01
    """c2, the constant entropy coefficient used when annealing is off."""
    minibatch_size: int = 100
    """Transitions per gradient step (Table 1's batch size)."""
    max_grad_norm: float = 0.3
    """Gradient clipping: maximum global gradient norm."""
    weight_decay: float = 1e-4
    """L2 regularisation in Adam."""
    normalize_advantages: bool = True
    """Standardise advantages within each minibatch."""
    torch_threads: int = 1
    """Torch threads during training; one keeps runs reproducible and lets jobs run side by side."""

    def __post_init__(self) -> None:
        for name in ("update_epochs", "rollout_steps", "buffer_size", "minibatch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"ppo.{name} must be at least 1, got {getattr(self, name)}")
        if self.buffer_size < self.rollout_steps:
            raise ValueError("ppo.buffer_size must be at least ppo.rollout_steps")
        if self.num_envs != 1:
            raise ValueError("ppo.num_envs: only 1 actor is implemented (the paper's N)")
        if self.entropy_anneal_unit not in ("episodes", "env_steps", "updates"):
            raise ValueError("ppo.entropy_anneal_unit must be episodes, env_steps or updates")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError("ppo.gamma and ppo.gae_lambda must lie in [0, 1]")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PPOConfig:
        """A config from a plan's ``[ppo]`` table; unknown keys are an error naming them."""
        return from_table(cls, values, "ppo")

    def as_dict(self) -> dict[str, Any]:
        """The hyperparameters as a JSON-able dict (kept in every version's metadata)."""
        return asdict(self)

    def entropy_coefficient(self, episodes: int, env_steps: int, updates: int) -> float:
        """The entropy bonus weight after this much training (linear annealing)."""
        if self.entropy_anneal_steps <= 0:
            return self.entropy_coef
        done = {"episodes": episodes, "env_steps": env_steps, "updates": updates}[self.entropy_anneal_unit]
        frac = min(1.0, done / self.entropy_anneal_steps)
        return self.entropy_start + frac * (self.entropy_end - self.entropy_start)


# ---------------------------------------------------------------------------------------------
# The learner's environment


class LearnerEnv(Protocol):
    """One agent's view of an environment: what the learner observes and the reward it learns from."""

    observation_shape: tuple[int, ...]
    action_count: int

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; the learner's first observation."""
        ...

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """(observation, reward, terminated, truncated, info); ``info["completed"]`` if known."""
        ...


# ---------------------------------------------------------------------------------------------
# GAE and the clipped objective


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_value: float,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al. 2016), one trajectory segment.

    ``values[t] = V(s_t)``; ``dones[t]`` says the episode ended with step ``t`` (no bootstrap past
    it); ``last_value`` is ``V`` of the state after the segment's last step. Returns
    (advantages, returns = advantages + values).
    """
    n = len(rewards)
    advantages = np.zeros(n, dtype=np.float64)
    next_value, next_advantage = float(last_value), 0.0
    for t in range(n - 1, -1, -1):
        not_done = 1.0 - float(dones[t])
        delta = rewards[t] + gamma * next_value * not_done - values[t]
        next_advantage = delta + gamma * gae_lambda * not_done * next_advantage
        advantages[t] = next_advantage
        next_value = values[t]
    return advantages.astype(np.float32), (advantages + values).astype(np.float32)


class LossTerms(NamedTuple):
    """The parts of one minibatch's PPO loss."""

    loss: torch.Tensor
    pg_loss: torch.Tensor
    v_loss: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def ppo_loss(
    logits: torch.Tensor,
    values: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    config: PPOConfig,
    entropy_coef: float,
) -> LossTerms:
    """The clipped surrogate objective, the value loss and the entropy bonus (PPO, eq. 9)."""
    logp_all = torch.log_softmax(logits, dim=-1)
    logprobs = logp_all.gather(1, actions[:, None]).squeeze(1)
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    if config.normalize_advantages and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    log_ratio = logprobs - old_logprobs
    ratio = log_ratio.exp()
    pg_loss = torch.max(
        -advantages * ratio, -advantages * ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)
    ).mean()
    v_loss = ((values - returns) ** 2).mean()
    loss = pg_loss - entropy_coef * entropy + config.value_coef * v_loss
    with torch.no_grad():
        # The low-variance KL estimator (http://joschu.net/blog/kl-approx.html).
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_fraction = ((ratio - 1).abs() > config.clip_coef).float().mean()
    return LossTerms(loss, pg_loss, v_loss, entropy, approx_kl, clip_fraction)


# ---------------------------------------------------------------------------------------------
# Networks


def init_network(spec: NetworkSpec, seed: int) -> Any:
    """The spec's module with orthogonal weights (gain √2 in the trunk, 0.01 on the policy head so
    the first policy is near uniform, 1 on the value head) and zero biases."""
    torch.manual_seed(seed)
    module = build_module(spec)
    for name, net in module.nets.items():
        layers: list[Any] = [*([] if net.conv is None else [net.conv]), *net.hidden]
        for layer in layers:
            nn.init.orthogonal_(layer.weight, math.sqrt(2))
            nn.init.zeros_(layer.bias)
        nn.init.orthogonal_(net.output.weight, 0.01 if name == "policy" else 1.0)
        nn.init.zeros_(net.output.bias)
    return module


# ---------------------------------------------------------------------------------------------
# Rollouts


class Rollout(NamedTuple):
    """One rollout's transitions, ready for the update."""

    observations: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    advantages: np.ndarray
    returns: np.ndarray


@dataclass
class EpisodeLog:
    """Per finished episode: the learner's return, its length, and whether the task was completed."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    completed: list[bool] = field(default_factory=list)

    def to_json(self) -> dict[str, list[Any]]:
        """As a checkpoint keeps it (``trainer.checkpoint``)."""
        return {"returns": self.returns, "lengths": self.lengths, "completed": self.completed}

    @classmethod
    def from_json(cls, saved: dict[str, list[Any]]) -> EpisodeLog:
        return cls(list(saved["returns"]), list(saved["lengths"]), list(saved["completed"]))


class _Runner:
    """The learner acting in its environment across rollouts (the episode in flight lives here)."""

    def __init__(self, env: LearnerEnv, seed: int) -> None:
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.observation = np.array(env.reset(seed=seed), dtype=np.float32)
        self.episode_return, self.episode_length = 0.0, 0
        self.log = EpisodeLog()
        self.env_steps = 0
        self.resume_streams: dict[str, Any] | None = None
        """The env's random streams just before the reset that began the episode in flight,
        when the last rollout ended at an episode's end (``trainer.checkpoint``): None when a
        full buffer cut the episode, and the run cannot save there."""

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """What a checkpoint keeps of the runner between two updates (JSON, tensors)."""
        assert self.resume_streams is not None
        return ({"log": self.log.to_json(), "env_steps": self.env_steps,
                 "rng": dict(self.rng.bit_generator.state), "env_streams": self.resume_streams},
                {"observation": torch.from_numpy(self.observation)})

    def resume(self, state: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
        """Continue from :meth:`state`: the env's streams go back to where they were before the
        reset of the saved episode, and the reset is done again (it must give the saved
        observation)."""
        self.observation = reset_as_saved(self.env, state["env_streams"], tensors["observation"])
        self.log = EpisodeLog.from_json(state["log"])
        self.env_steps = int(state["env_steps"])
        self.rng.bit_generator.state = state["rng"]
        self.resume_streams = state["env_streams"]

    def collect(self, net: FastNetwork, config: PPOConfig, episodes_left: int) -> Rollout:
        """At least ``rollout_steps`` steps, then to the end of the episode (at most ``buffer_size``),
        or until ``episodes_left`` episodes have finished."""
        shape = self.env.observation_shape
        cap = config.buffer_size
        obs = np.zeros((cap, *shape), dtype=np.float32)
        actions = np.zeros(cap, dtype=np.int64)
        logprobs = np.zeros(cap, dtype=np.float32)
        rewards = np.zeros(cap, dtype=np.float64)
        values = np.zeros(cap, dtype=np.float64)
        dones = np.zeros(cap, dtype=np.bool_)
        n, finished = 0, 0
        self.resume_streams = None
        while n < cap:
            obs[n] = self.observation
            logits, values[n] = net.logits_and_value(self.observation)
            action, logprob = sample_action(logits, self.rng)
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            actions[n], logprobs[n] = action, logprob
            self.episode_return += reward
            self.episode_length += 1
            if truncated and not terminated:
                # A time limit, not an end: the critic stands in for the cut-off future.
                reward += config.gamma * net.value(next_obs)
            rewards[n], dones[n] = reward, terminated or truncated
            n += 1
            if dones[n - 1]:
                self.log.returns.append(self.episode_return)
                self.log.lengths.append(self.episode_length)
                self.log.completed.append(bool(info.get("completed", False)))
                self.episode_return, self.episode_length = 0.0, 0
                finished += 1
                ending = n >= config.rollout_steps or finished >= episodes_left
                if ending:  # the next rollout's first episode: where a checkpoint resumes
                    self.resume_streams = random_streams(self.env)
                next_obs = self.env.reset()
                if ending:
                    self.observation = np.array(next_obs, dtype=np.float32)
                    break
            self.observation = np.array(next_obs, dtype=np.float32)
        self.env_steps += n
        last_value = 0.0 if dones[n - 1] else net.value(self.observation)
        advantages, returns = compute_gae(
            rewards[:n], values[:n], dones[:n], last_value, config.gamma, config.gae_lambda
        )
        return Rollout(obs[:n], actions[:n], logprobs[:n], advantages, returns)


# ---------------------------------------------------------------------------------------------
# The update


def update(
    module: Any,
    optimizer: torch.optim.Optimizer,
    rollout: Rollout,
    config: PPOConfig,
    entropy_coef: float,
    generator: torch.Generator,
) -> dict[str, float]:
    """K epochs of minibatch gradient steps on one rollout; the last epoch's mean loss terms."""
    grid = GridForward.build(module, rollout.observations)
    b_obs = torch.from_numpy(rollout.observations)
    b_actions = torch.from_numpy(rollout.actions)
    b_logprobs = torch.from_numpy(rollout.logprobs)
    b_advantages = torch.from_numpy(rollout.advantages)
    b_returns = torch.from_numpy(rollout.returns)
    n = len(b_actions)
    params = [p for p in module.parameters()]
    sums = np.zeros(5)
    count = 0
    for epoch in range(config.update_epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, config.minibatch_size):
            idx = order[start:start + config.minibatch_size]
            out = module(b_obs[idx]) if grid is None else grid(idx.numpy())
            terms = ppo_loss(out["policy"], out["value"].squeeze(-1), b_actions[idx], b_logprobs[idx],
                             b_advantages[idx], b_returns[idx], config, entropy_coef)
            optimizer.zero_grad(set_to_none=True)
            terms.loss.backward()
            nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
            optimizer.step()
            if epoch == config.update_epochs - 1:
                sums += [float(t.detach()) for t in terms[1:]]
                count += 1
    means = sums / max(count, 1)
    return dict(zip(("pg_loss", "v_loss", "entropy", "approx_kl", "clip_fraction"), means.tolist(),
                    strict=True))


# ---------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainResult:
    """What a training run produced: the trained module, its spec, and what happened."""

    module: Any
    spec: dict[str, Any]
    episodes: EpisodeLog
    updates: list[dict[str, float]]
    env_steps: int
    wall_time_s: float
    abandoned: bool = False
    """True when a :class:`RestartRule` stopped this run before its budget."""
    resumed: list[dict[str, Any]] = field(default_factory=list)
    """Each time the run resumed from a :class:`Checkpoint`: at which episode, whose save."""

    def tensors(self) -> dict[str, np.ndarray]:
        """The trained weights, named as the artifact format names them."""
        return {k: v.numpy().copy() for k, v in self.module.state_dict_for_artifact().items()}

    def summary(self, last: int = 100) -> dict[str, float]:
        """Mean return and completion over the last ``last`` episodes, steps and speed."""
        returns = self.episodes.returns[-last:]
        completed = self.episodes.completed[-last:]
        return {
            "episodes": len(self.episodes.returns),
            "env_steps": self.env_steps,
            "wall_time_s": round(self.wall_time_s, 3),
            "steps_per_s": round(self.env_steps / max(self.wall_time_s, 1e-9), 1),
            "final_mean_return": float(np.mean(returns)) if returns else float("nan"),
            "final_completion_rate": float(np.mean(completed)) if completed else float("nan"),
        }


ProgressCallback = Callable[[dict[str, float]], None]


def train(
    env: LearnerEnv,
    spec: dict[str, Any],
    config: PPOConfig,
    *,
    episodes: int,
    seed: int,
    progress: ProgressCallback | None = None,
    abandon_below: RestartRule | None = None,
    checkpoint: Checkpoint | None = None,
    checkpoint_extra: dict[str, Any] | None = None,
) -> TrainResult:
    """Train the spec's policy and value networks with PPO for ``episodes`` episodes of ``env``.

    With ``abandon_below``, the run stops (``abandoned=True``) at the first update after the rule's
    ``by_episode`` when the completion rate over its window is below ``min_completion``. With
    ``checkpoint``, the run resumes from its saved state when there is one (for the same seed) and
    saves between updates (with ``checkpoint_extra`` beside it); the file goes when the run ends.
    """
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    parsed = parse_spec(spec)
    if "policy" not in parsed.networks or "value" not in parsed.networks:
        raise ValueError("PPO needs a spec with a policy and a value network")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        module = init_network(parsed, seed)
        # fused: one kernel per step over all parameters (measured 10-15% off a cooking update
        # against foreach=True, which was itself faster than the per-parameter loop).
        optimizer = torch.optim.Adam(module.parameters(), lr=config.learning_rate, eps=1e-5,
                                     weight_decay=config.weight_decay, fused=True)
        generator = torch.Generator().manual_seed(seed)
        fast = FastNetwork.from_module(parsed, module)  # views: they follow the optimiser's steps
        runner = _Runner(env, seed)
        history: list[dict[str, float]] = []
        resumed: list[dict[str, Any]] = []
        abandoned = False
        start = time.perf_counter()
        saved = checkpoint.load() if checkpoint is not None else None
        if saved is not None and saved.state.get("seed") == seed and "runner" in saved.state:
            history, resumed = resume_run(saved, module, optimizer, generator, runner)
            start -= saved.state["wall_time_s"]
        last_save = time.perf_counter()
        while len(runner.log.returns) < episodes:
            done_before = len(runner.log.returns)
            rollout = runner.collect(fast, config, episodes - done_before)
            coef = config.entropy_coefficient(done_before, runner.env_steps - len(rollout.actions),
                                              len(history))
            stats = update(module, optimizer, rollout, config, coef, generator)
            new_returns = runner.log.returns[done_before:]
            new_completed = runner.log.completed[done_before:]
            stats |= {
                "env_steps": float(runner.env_steps),
                "episodes": float(len(runner.log.returns)),
                "entropy_coef": coef,
                "mean_return": float(np.mean(new_returns)) if new_returns else float("nan"),
                "completion_rate": float(np.mean(new_completed)) if new_completed else float("nan"),
                "steps_per_s": runner.env_steps / max(time.perf_counter() - start, 1e-9),
            }
            history.append(stats)
            if progress is not None:
                progress(stats)
            if abandon_below is not None and done_before < abandon_below.by_episode:
                rate = abandon_below.window_completion(runner.log.completed)
                if rate is not None and rate < abandon_below.min_completion:
                    abandoned = True
                    break
            if checkpoint is not None and time.perf_counter() - last_save >= checkpoint.every_s \
                    and len(runner.log.returns) < episodes and runner.resume_streams is not None:
                state, tensors = runner.state()
                tensors |= run_tensors(module, optimizer, generator)
                checkpoint.save({"seed": seed, "runner": state, "history": history_to_json(history),
                                 "resumed": resumed, "wall_time_s": time.perf_counter() - start,
                                 **(checkpoint_extra or {})}, tensors)
                last_save = time.perf_counter()
        wall = time.perf_counter() - start
        if checkpoint is not None:
            checkpoint.remove()
    finally:
        torch.set_num_threads(threads)
    return TrainResult(module.eval(), parsed.to_json(), runner.log, history, runner.env_steps, wall,
                       abandoned, resumed)
