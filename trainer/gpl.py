"""GPL-Q: graph-based policy learning for open ad hoc teamwork (Rahman et al., ICML 2021).

The paper's baseline on Level-Based Foraging (its Fig. 10). One learner (``agent_0``) acts among
teammates it does not control, whose number changes as they enter and leave. Three parts, named
as in the GPL paper:

- **type inference** — an LSTM per agent over that agent's observation history; its hidden state
  ``θ_i`` is the agent's *type vector*. There are two such nets: one feeds the joint action value,
  the other the agent model. An agent that enters starts from a zero state; one that leaves is
  dropped.
- **the agent model** ``q(a_i | s)`` — a graph neural network over the agents present (a fully
  connected graph: an edge MLP makes a message from each agent to each other, a node MLP reads an
  agent's type and the sum of its incoming messages) that predicts each teammate's action
  distribution; trained by cross-entropy on the teammates' actual actions.
- **the joint action value** as a coordination graph: individual utilities
  ``Q_i(a_i) = MLP([θ_i, θ_j])`` and pairwise utilities ``Q_ik(a_i, a_k) = (C_ik C_ki^T)[a_i, a_k]``
  with ``C_ik = MLP([θ_i, θ_k, θ_j])`` an ``|A| × K`` factor (a low-rank, symmetric product),
  ``θ_j`` the learner's type. ``Q(s, a) = Σ_i Q_i(a_i) + Σ_{i<k} Q_ik(a_i, a_k)``.

The learner's action values marginalise the teammates' actions under the agent model (the paper's
eq. for ``Q(s, a_j)``)::

    Q(s, a_j) = Q_j(a_j) + Σ_{i≠j} E_{q_i}[Q_i(a_i) + Q_ji(a_j, a_i)] + Σ_{i<k; i,k≠j} E_{q_i q_k}[Q_ik]

Learning is Q-learning with a target network (soft updates): the joint value of the joint action
actually taken regresses on ``r + γ max_a Q̄(s', a)``, the marginal value of the target network;
``P`` open episodes run side by side and every ``update_every`` steps one gradient step is taken
on their transitions, the LSTM states carried on and cut off there (GPL's online training with
truncated back-propagation through time). Exploration is ε-greedy.

Nothing fixes the team size: every tensor is ``(batch, agents, …)`` with a mask of who is present,
so one network acts for 1, 3 or 5 agents. The training world (:class:`OpenForaging`) is the
project's foraging environment whose lbforaging players are removed and added between steps.
The network's tensors and sizes are the ``gpl`` architecture of the ``coexist.network/1`` spec
(``docs/artifact-format.md``); ``docs/training.md`` and ``docs/evaluation.md`` say how it is trained
and evaluated.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from policy_store.networks import SPEC_FORMAT, NetworkSpec, SubnetSpec, parse_spec
from trainer import envs
from trainer.config import from_table
from trainer.envs.foraging import coordinate_views
from trainer.fast import FastNetwork, sample_actions

State = tuple[Tensor, Tensor, Tensor, Tensor]
"""LSTM states per agent: (h, c) of the value's type net, then (h, c) of the agent model's; each
``(batch, agents, type_dim)``."""

LEARNER = 0
"""The learner is the first agent of every row."""

TURNOVERS = ("chance", "timers")
"""How teammates enter and leave an open episode (``GPLConfig.turnover``)."""

OBSERVATIONS = ("grid", "coordinates")
"""What GPL's type inference reads of each agent (``GPLConfig.observation``)."""


@dataclass(frozen=True)
class GPLConfig:
    """GPL-Q's hyperparameters (a plan's ``[gpl].gpl`` table; every field below)."""

    gamma: float = 0.99
    """Discount factor of the Q-learning target."""
    learning_rate: float = 5e-4
    """Adam's step size."""
    parallel_envs: int = 8
    """Open episodes run side by side (GPL trains online on several environments at once)."""
    update_every: int = 4
    """Environment steps (of every parallel episode) between two gradient steps; also the length
    of the truncated back-propagation through the LSTMs."""
    target_tau: float = 0.01
    """Soft target-network update after each gradient step: θ̄ ← τ θ + (1 − τ) θ̄."""
    epsilon_start: float = 1.0
    """ε of ε-greedy exploration at the start."""
    epsilon_end: float = 0.05
    """ε once annealed."""
    epsilon_fraction: float = 0.5
    """Share of the budget (env steps with ``env_steps``, else episodes) over which ε falls
    linearly from start to end."""
    env_steps: int = 0
    """The budget in env steps (the transitions of all parallel episodes together): training stops
    there and ε anneals over it, whatever the machine's speed. 0: the job's episode budget."""
    model_loss_weight: float = 1.0
    """Weight of the agent model's cross-entropy beside the Q-learning loss."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of each step."""
    min_agents: int = 1
    """Fewest agents present (the learner included) when an episode starts."""
    max_agents: int = 3
    """Most agents present at once in training (the learner included)."""
    leave_probability: float = 0.005
    """Chance per step that a present teammate leaves the field."""
    enter_probability: float = 0.01
    """Chance per step that an absent teammate enters (at a random free cell, a random level)."""
    turnover: str = "chance"
    """How teammates come and go: ``chance`` (each step, ``leave_probability`` and
    ``enter_probability``) or ``timers`` (GPL's open LBF: a teammate stays a number of steps drawn
    from ``stay_steps``, then leaves as long as two agents remain, and enters again, with a new
    cell and level, ``absent_steps`` later if a slot is free)."""
    stay_steps: tuple[int, ...] = (10, 19)
    """``timers``: the inclusive range a teammate's stay is drawn from."""
    absent_steps: tuple[int, ...] = (15, 24)
    """``timers``: the inclusive range a teammate's absence is drawn from."""
    observation: str = "grid"
    """What type inference reads of each agent: ``grid``, its task view (4 × F × F); or
    ``coordinates``, the raw numbers GPL's authors use: its own (row, col, level) and every food's
    (``trainer.envs.foraging.coordinate_views``). A ``gpl`` network whose input is 1-D reads
    coordinates."""
    team_reward: bool = True
    """The learner is paid the food the whole team loads (ad hoc teamwork optimises the team's
    return); false: only the food it loads itself. Its step penalty applies either way."""
    full_food: bool = False
    """Without ``team_reward``: each load the learner takes part in pays it the food's whole level
    (GPL's open LBF pays every loader so), not its level-weighted share (lbforaging's)."""
    encoder_hidden: tuple[int, ...] = (128,)
    """Hidden layers of the MLP that encodes an agent's observation before its LSTM."""
    type_dim: int = 64
    """Size of a type vector (the LSTM's hidden state)."""
    utility_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the individual and pairwise utility MLPs."""
    pair_rank: int = 6
    """Rank K of each pairwise utility's factorisation."""
    model_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the agent model's edge and node MLPs."""
    message_dim: int = 32
    """Size of the agent model's edge messages."""
    eval_every: int = 0
    """Env steps between two greedy evaluations during training (0: none). Each plays
    ``eval_episodes`` open episodes on seeds of its own (the training's random streams untouched)
    and records the mean return: the greedy-return curve of the metadata."""
    eval_episodes: int = 8
    """Open episodes of each greedy evaluation."""
    torch_threads: int = 1
    """Torch threads while training (one: jobs run side by side, one per core)."""
    time_limit_s: float = 0.0
    """Stop once this much wall time has passed, with fewer episodes than the budget (0: off).
    A run cut short by it depends on the machine's speed, so it is not reproducible bit for bit;
    the metadata records the episodes actually trained."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError("gamma must be in [0, 1]")
        if self.learning_rate <= 0 or self.target_tau <= 0 or self.target_tau > 1:
            raise ValueError("learning_rate must be positive and target_tau in (0, 1]")
        for name in ("parallel_envs", "update_every", "type_dim", "pair_rank", "message_dim",
                     "torch_threads", "min_agents", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1")
        for name in ("time_limit_s", "env_steps", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative")
        if self.turnover not in TURNOVERS:
            raise ValueError(f"turnover must be one of {list(TURNOVERS)}, got {self.turnover!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {self.observation!r}")
        for name in ("stay_steps", "absent_steps"):
            span = tuple(int(v) for v in getattr(self, name))
            if len(span) != 2 or not 1 <= span[0] <= span[1]:
                raise ValueError(f"{name} must be [low, high] with 1 <= low <= high")
            object.__setattr__(self, name, span)
        if self.max_agents < self.min_agents:
            raise ValueError("max_agents must be at least min_agents")
        for name in ("epsilon_start", "epsilon_end", "epsilon_fraction", "leave_probability",
                     "enter_probability"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        for name in ("encoder_hidden", "utility_hidden", "model_hidden"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GPLConfig:
        """A config from a plan's table; unknown keys are an error naming them."""
        return from_table(cls, values, "gpl")

    def as_dict(self) -> dict[str, Any]:
        """JSON-able, as kept in the version's metadata."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def epsilon(self, done: int, budget: int) -> float:
        """ε after ``done`` of ``budget`` (env steps or episodes)."""
        span = max(1.0, self.epsilon_fraction * budget)
        frac = min(1.0, done / span)
        return self.epsilon_start + frac * (self.epsilon_end - self.epsilon_start)


def gpl_spec(input_shape: Sequence[int], action_count: int, config: GPLConfig) -> dict[str, Any]:
    """The ``coexist.network/1`` spec of a GPL network reading each agent's task view."""
    return {"format": SPEC_FORMAT, "input_shape": [int(d) for d in input_shape], "activation": "relu",
            "networks": {"q": {"architecture": "gpl", "hidden": list(config.encoder_hidden),
                               "output": int(action_count), "type_dim": config.type_dim,
                               "utility_hidden": list(config.utility_hidden),
                               "pair_rank": config.pair_rank, "model_hidden": list(config.model_hidden),
                               "message_dim": config.message_dim}}}


# ---------------------------------------------------------------------------------------------
# The network


def _linear_stack(width: int, hidden: Sequence[int]) -> tuple[nn.ModuleList, int]:
    """Linear layers ``width → hidden[0] → … → hidden[-1]`` and the last width."""
    layers = []
    for size in hidden:
        layers.append(nn.Linear(width, size))
        width = size
    return nn.ModuleList(layers), width


class _MLP(nn.Module):
    """``hidden.{i}`` layers with the activation, then a linear ``output``."""

    def __init__(self, width: int, hidden: Sequence[int], output: int, act: type[nn.Module]) -> None:
        super().__init__()
        self.hidden, width = _linear_stack(width, hidden)
        self.output = nn.Linear(width, output)
        self.act = act()

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.hidden:
            x = self.act(layer(x))
        return self.output(x)


class _TypeInference(nn.Module):
    """An encoder MLP into an LSTM cell; the cell's hidden state is the agent's type vector."""

    def __init__(self, width: int, hidden: Sequence[int], type_dim: int, act: type[nn.Module]) -> None:
        super().__init__()
        self.encoder, width = _linear_stack(width, hidden)
        self.lstm = nn.LSTMCell(width, type_dim)
        self.act = act()

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        for layer in self.encoder:
            x = self.act(layer(x))
        h, c = self.lstm(x, (h, c))
        return h, c


@dataclass
class GPLOutput:
    """One step of the network for a batch of teams (``B`` rows, ``N`` agent slots, ``A`` actions)."""

    q: Tensor
    """(B, A): the learner's action values, teammates' actions marginalised under the agent model."""
    individual: Tensor
    """(B, N, A): individual utilities Q_i(a_i)."""
    factors: Tensor
    """(B, N, N, A, K): pairwise factors C_ik; Q_ik(a, b) = Σ_r C_ik[a, r] C_ki[b, r]."""
    model_logits: Tensor
    """(B, N, A): the agent model's action logits for every agent (the learner's row unused)."""
    mask: Tensor
    """(B, N) bool: who is present."""


def marginal_q(individual: Tensor, factors: Tensor, probs: Tensor, mask: Tensor) -> Tensor:
    """The learner's (row 0's) action values with every other present agent's action drawn from
    ``probs``: ``Q_j(a) + Σ_i E[Q_i + Q_ji(a, ·)] + Σ_{i<k} E[Q_ik]`` over present teammates."""
    n = individual.shape[1]
    others = mask.clone()
    others[:, LEARNER] = False
    om = others.to(individual.dtype)
    q = individual[:, LEARNER]
    q = q + (om * (probs * individual).sum(-1)).sum(1, keepdim=True)
    # u[b, i, k] = Σ_a q_i(a) C_ik[a, :]: agent i's factor towards k, its action marginalised.
    u = torch.einsum("bia,bikar->bikr", probs, factors)
    q = q + torch.einsum("bi,biar,bir->ba", om, factors[:, LEARNER], u[:, :, LEARNER])
    off_diagonal = 1.0 - torch.eye(n, dtype=individual.dtype)
    pairs = om[:, :, None] * om[:, None, :] * off_diagonal
    teammates = 0.5 * (pairs * (u * u.transpose(1, 2)).sum(-1)).sum((1, 2))
    return q + teammates[:, None]


def joint_q(individual: Tensor, factors: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
    """(B,): the coordination graph's value of the joint action ``actions`` (B, N) of those present:
    ``Σ_i Q_i(a_i) + Σ_{i<k} Q_ik(a_i, a_k)``."""
    b, n, _, _, k = factors.shape
    m = mask.to(individual.dtype)
    own = individual.gather(-1, actions[..., None]).squeeze(-1)
    index = actions[:, :, None, None, None].expand(b, n, n, 1, k)
    g = factors.gather(3, index).squeeze(3)  # g[b, i, k] = C_ik[a_i, :]
    pairs = m[:, :, None] * m[:, None, :] * (1.0 - torch.eye(n, dtype=individual.dtype))
    return (m * own).sum(1) + 0.5 * (pairs * (g * g.transpose(1, 2)).sum(-1)).sum((1, 2))


class GPLNetwork(nn.Module):
    """Type inference, agent model and coordination-graph utilities of one ``gpl`` spec network.

    Its ``state_dict`` keys, prefixed with the spec's network name (``q.``), are exactly the
    tensors ``policy_store.networks.expected_tensors`` names for the spec.
    """

    def __init__(self, spec: NetworkSpec) -> None:
        super().__init__()
        net = spec.networks.get("q")
        if net is None or net.architecture != "gpl":
            raise ValueError("a GPL network needs a spec whose network 'q' has the gpl architecture")
        self.spec = spec
        self.net: SubnetSpec = net
        act: type[nn.Module] = nn.Tanh if spec.activation == "tanh" else nn.ReLU
        t, a = net.type_dim, net.output
        self.type_dim, self.actions, self.rank = t, a, net.pair_rank
        self.type_q = _TypeInference(spec.input_size, net.hidden, t, act)
        self.type_model = _TypeInference(spec.input_size, net.hidden, t, act)
        self.individual = _MLP(2 * t, net.utility_hidden, a, act)
        self.pairwise = _MLP(3 * t, net.utility_hidden, a * net.pair_rank, act)
        self.model_edge = _MLP(2 * t, net.model_hidden, net.message_dim, act)
        self.model_node = _MLP(t + net.message_dim, net.model_hidden, a, act)

    def initial_state(self, batch: int, agents: int) -> State:
        """Zero LSTM states: nobody has been seen yet."""
        zeros = torch.zeros(batch, agents, self.type_dim)
        return zeros, zeros.clone(), zeros.clone(), zeros.clone()

    def forward(self, obs: Tensor, mask: Tensor, state: State) -> tuple[GPLOutput, State]:
        """One step: ``obs`` (B, N, *view) of every slot, ``mask`` (B, N) who is present (the
        learner always, in slot 0), ``state`` from the previous step. Absent slots' states are
        zeroed, so an agent that (re-)enters starts from nothing."""
        b, n = mask.shape
        x = obs.reshape(b * n, -1)
        keep = mask.to(x.dtype)[..., None]
        hq, cq = self.type_q(x, state[0].reshape(b * n, -1), state[1].reshape(b * n, -1))
        hm, cm = self.type_model(x, state[2].reshape(b * n, -1), state[3].reshape(b * n, -1))
        new: State = (hq.reshape(b, n, -1) * keep, cq.reshape(b, n, -1) * keep,
                      hm.reshape(b, n, -1) * keep, cm.reshape(b, n, -1) * keep)
        theta_q, theta_m = new[0], new[2]
        individual, factors = self.utilities(theta_q)
        logits = self.agent_model(theta_m, mask)
        probs = torch.softmax(logits, dim=-1).detach()
        q = marginal_q(individual, factors, probs, mask)
        return GPLOutput(q, individual, factors, logits, mask), new

    def utilities(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Individual utilities (B, N, A) and pairwise factors (B, N, N, A, K) from type vectors."""
        b, n, t = theta.shape
        learner = theta[:, LEARNER:LEARNER + 1].expand(b, n, t)
        individual = self.individual(torch.cat([theta, learner], -1))
        ti = theta[:, :, None].expand(b, n, n, t)
        tk = theta[:, None, :].expand(b, n, n, t)
        tj = theta[:, None, None, LEARNER].expand(b, n, n, t)
        factors = self.pairwise(torch.cat([ti, tk, tj], -1)).reshape(b, n, n, self.actions, self.rank)
        return individual, factors

    def agent_model(self, theta: Tensor, mask: Tensor) -> Tensor:
        """Action logits (B, N, A) of each agent from a message-passing step over those present."""
        b, n, t = theta.shape
        sender = theta[:, :, None].expand(b, n, n, t)
        receiver = theta[:, None, :].expand(b, n, n, t)
        messages = self.model_edge(torch.cat([sender, receiver], -1))  # [b, k, i]: from k to i
        m = mask.to(theta.dtype)
        edges = m[:, :, None] * m[:, None, :] * (1.0 - torch.eye(n, dtype=theta.dtype))
        incoming = (edges[..., None] * messages).sum(1)
        return self.model_node(torch.cat([theta, incoming], -1))

    def state_dict_for_artifact(self) -> dict[str, Tensor]:
        """Tensors named as the artifact format names them (``q.`` + the module's keys)."""
        return {f"q.{k}": v.detach().contiguous() for k, v in self.state_dict().items()}

    def load_artifact_tensors(self, tensors: dict[str, Any]) -> None:
        """Load tensors named as in the artifact (numpy arrays or torch tensors)."""
        state = {k.removeprefix("q."): torch.as_tensor(np.asarray(v, dtype=np.float32))
                 for k, v in tensors.items()}
        self.load_state_dict(state, strict=True)


def load_network(spec: dict[str, Any] | NetworkSpec, tensors: dict[str, Any]) -> GPLNetwork:
    """A GPL network in eval mode holding a stored version's tensors."""
    parsed = spec if isinstance(spec, NetworkSpec) else parse_spec(spec)
    net = GPLNetwork(parsed)
    net.load_artifact_tensors(tensors)
    return net.eval()


# ---------------------------------------------------------------------------------------------
# The open team: foraging with teammates entering and leaving


class OpenForaging:
    """One foraging episode whose teammates enter and leave between steps.

    ``slots`` agents at most, the learner always in slot 0. The game is the project's foraging
    env (lbforaging underneath); a teammate that leaves has its lbforaging player taken off the
    field, one that enters gets a new player on a random free cell with a random level. Views are
    the env's own task views of whoever is present. Teammates come and go by ``turnover``
    (``GPLConfig.turnover``): by chance each step, or by timers.
    """

    def __init__(self, slots: int, options: dict[str, Any], rng: np.random.Generator, *,
                 min_agents: int = 1, leave_probability: float = 0.0,
                 enter_probability: float = 0.0, turnover: str = "chance",
                 stay_steps: tuple[int, ...] = (10, 19), absent_steps: tuple[int, ...] = (15, 24),
                 observation: str = "grid") -> None:
        if turnover not in TURNOVERS:
            raise ValueError(f"turnover must be one of {list(TURNOVERS)}, got {turnover!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {observation!r}")
        opts = {k: v for k, v in options.items() if k not in ("n_agents", "goals")}
        self.env = envs.make("foraging", n_agents=slots, **opts)
        self.slots, self.rng = slots, rng
        self.min_agents = min(min_agents, slots)
        self.leave_probability, self.enter_probability = leave_probability, enter_probability
        self.turnover, self.stay_steps, self.absent_steps = turnover, stay_steps, absent_steps
        self.view_shape = tuple(self.env.spec().observation_shapes["task"])
        self.observation = observation
        self.input_shape = (self.view_shape if observation == "grid"
                            else (self.env.coordinate_size,))
        """What the GPL network reads of each slot (:meth:`inputs`)."""
        self.max_steps = self.env.max_steps
        self.step_penalty = self.env.step_penalty
        self.players: list[Any] = []
        self.present = np.zeros(slots, dtype=bool)
        self.timer = np.zeros(slots, dtype=np.int64)
        """``timers``: steps a present teammate still stays, or an absent one still waits."""
        self.t = 0

    @classmethod
    def for_config(cls, config: GPLConfig, options: dict[str, Any], rng: np.random.Generator) -> OpenForaging:
        """The open episode ``config`` trains in."""
        return cls(config.max_agents, options, rng, min_agents=config.min_agents,
                   leave_probability=config.leave_probability, enter_probability=config.enter_probability,
                   turnover=config.turnover, stay_steps=config.stay_steps, absent_steps=config.absent_steps,
                   observation=config.observation)

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """A new episode with a random team size in [min_agents, slots]; (views, mask)."""
        lbf = self.env.lbf
        if self.players:  # every slot's player back on the field: lbforaging spawns them all
            lbf.players = list(self.players)
        self.env.reset(seed=seed)
        self.players = list(lbf.players)
        size = int(self.rng.integers(self.min_agents, self.slots + 1))
        self.present[:] = False
        self.present[0] = True
        if size > 1:
            self.present[1 + self.rng.permutation(self.slots - 1)[:size - 1]] = True
        if self.turnover == "timers":
            for s in range(1, self.slots):
                self.timer[s] = self._draw(self.stay_steps if self.present[s] else self.absent_steps)
        self._sync()
        self.t = 0
        return self.observe(), self.present.copy()

    def _draw(self, span: tuple[int, ...]) -> int:
        return int(self.rng.integers(span[0], span[1] + 1))

    def _sync(self) -> None:
        lbf = self.env.lbf
        lbf.players = [self.players[s] for s in np.flatnonzero(self.present)]
        lbf._gen_valid_moves()

    def observe(self) -> np.ndarray:
        """(slots, *view): each present agent's task view; zeros for absent slots."""
        out = np.zeros((self.slots, *self.view_shape), dtype=np.float32)
        out[self.present] = self.env._observe()  # the env's own view builder, on who is present
        return out

    def inputs(self, views: np.ndarray) -> np.ndarray:
        """(slots, *input_shape): what the GPL network reads of each slot (zeros for absent ones),
        given this step's task views from :meth:`observe`."""
        if self.observation == "grid":
            return views
        out = np.zeros((self.slots, *self.input_shape), dtype=np.float32)
        out[self.present] = coordinate_views(self.env.lbf, int(self.env.food_count))
        return out

    def step(self, actions: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """Act for the present slots; (each slot's share of the food loaded, the whole level of the
        food each slot helped load, terminated, truncated).

        Call :meth:`change_team` and :meth:`observe` after it for the next step's team and views.
        """
        lbf = self.env.lbf
        present = np.flatnonzero(self.present)
        before = lbf.field.copy()
        _, rewards, _, _, _ = lbf.step(tuple(int(actions[int(s)]) for s in present))
        food, full = np.zeros(self.slots), np.zeros(self.slots)
        total = float(lbf._food_spawned)  # lbforaging normalises by the food spawned: undone here
        eaten = (before > 0) & (lbf.field == 0)
        for s, r in zip(present, rewards, strict=True):
            if r > 0:
                food[s] = round(r * total, 9)
                full[s] = _loaded_level(before, eaten, self.players[s].position)
        self.t += 1
        terminated = int(lbf.field.sum()) == 0
        truncated = not terminated and self.t >= self.max_steps
        return food, full, terminated, truncated

    def change_team(self) -> list[int]:
        """Teammates leave and enter; the slots that entered (their history restarts)."""
        if self.turnover == "timers":
            leaving, entering = self._by_timers()
        elif self.leave_probability == 0.0 and self.enter_probability == 0.0:
            return []
        else:
            leaving = [s for s in range(1, self.slots)
                       if self.present[s] and self.rng.random() < self.leave_probability]
            self.present[leaving] = False
            entering = [s for s in range(1, self.slots)
                        if not self.present[s] and s not in leaving
                        and self.rng.random() < self.enter_probability]
        entered = [s for s in entering if self._enter(s)]
        if leaving or entered:
            self._sync()
        return entered

    def _by_timers(self) -> tuple[list[int], list[int]]:
        """GPL's open LBF: stays and absences run down; those due leave while two agents remain
        (the learner keeps a teammate), those due enter while a slot of the team is free."""
        self.timer[1:] -= 1
        due = [s for s in range(1, self.slots) if self.present[s] and self.timer[s] <= 0]
        leaving = due[:max(0, int(self.present.sum()) - 2)]  # the rest stay until a later step
        for s in leaving:
            self.present[s] = False
            self.timer[s] = self._draw(self.absent_steps)
        entering = [s for s in range(1, self.slots)
                    if not self.present[s] and s not in leaving and self.timer[s] <= 0]
        return leaving, entering

    def _enter(self, slot: int) -> bool:
        """A new player for ``slot`` on a random free cell with a random level; false if none is free."""
        cell = self._free_cell()
        if cell is None:
            return False
        level = int(self.rng.integers(self.env.min_player_level, self.env.max_player_level + 1))
        self.players[slot].setup(cell, level, self.env.lbf.field_size)
        self.present[slot] = True
        if self.turnover == "timers":
            self.timer[slot] = self._draw(self.stay_steps)
        return True

    def _free_cell(self) -> tuple[int, int] | None:
        lbf = self.env.lbf
        free = lbf.field == 0
        for s in np.flatnonzero(self.present):
            free[self.players[s].position] = False
        cells = np.argwhere(free)
        if len(cells) == 0:
            return None
        r, c = cells[int(self.rng.integers(len(cells)))]
        return int(r), int(c)

    def reward(self, config: GPLConfig, food: np.ndarray, full: np.ndarray) -> float:
        """The learner's reward for a step (``config``'s team_reward and full_food), less its step
        penalty."""
        if config.team_reward:
            paid = float(food.sum())
        else:
            paid = float(full[LEARNER] if config.full_food else food[LEARNER])
        return paid - self.step_penalty

    @property
    def cleared(self) -> bool:
        """All food loaded."""
        return int(self.env.lbf.field.sum()) == 0


def _loaded_level(before: np.ndarray, eaten: np.ndarray, position: tuple[int, int]) -> float:
    """The level of the food a loader next to ``position`` took this step (the highest, should two
    foods beside it have gone at once)."""
    r, c = position
    levels = [before[y, x] for y, x in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
              if 0 <= y < before.shape[0] and 0 <= x < before.shape[1] and eaten[y, x]]
    return float(max(levels, default=0.0))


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


def teammate_actions(task_policy: FastNetwork, views: np.ndarray, mask: np.ndarray,
                     rng: np.random.Generator, *, learner: bool = False) -> np.ndarray:
    """(B, slots) actions of rows' views (B, slots, *view) and who is present (B, slots): every
    present teammate samples the task policy, all of them in one batched forward. The learner's
    column is 0 unless ``learner``, when it samples the task policy too."""
    actions = np.zeros(mask.shape, dtype=np.int64)
    acting = np.array(mask, dtype=bool)
    acting[:, LEARNER] = learner
    if acting.any():
        actions[acting] = sample_actions(task_policy.forward_many("policy", views[acting]), rng)
    return actions


def _zero_rows(state: State, rows: Sequence[int]) -> State:
    if not rows:
        return state
    out = tuple(s.clone() for s in state)
    for s in out:
        s[list(rows)] = 0.0
    return out  # type: ignore[return-value]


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
                    state = _zero_rows_slots(state, k, entered)
                    tstate = _zero_rows_slots(tstate, k, entered)
            inputs[k] = w.inputs(views[k])
        state, tstate = _zero_rows(state, reset_rows), _zero_rows(tstate, reset_rows)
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


def _zero_rows_slots(state: State, row: int, slots: Sequence[int]) -> State:
    """Zero the LSTM states of ``slots`` of one row (agents that just entered)."""
    out = tuple(s.clone() for s in state)
    for s in out:
        s[row, list(slots)] = 0.0
    return out  # type: ignore[return-value]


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
                gpl.state = _zero_rows_slots(gpl.state, e, entered)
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
