"""GPL-Q's network (:class:`GPLNetwork`): type inference, the agent model and the coordination
graph's joint action value; the LSTM state helpers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from policy_store.networks import NetworkSpec, SubnetSpec, parse_spec
from trainer.gpl.config import LEARNER, State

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


def zero_rows(state: State, rows: Sequence[int]) -> State:
    """The LSTM states with every agent of ``rows`` zeroed (episodes that start again)."""
    if not rows:
        return state
    out = tuple(s.clone() for s in state)
    for s in out:
        s[list(rows)] = 0.0
    return out  # type: ignore[return-value]


def zero_slots(state: State, row: int, slots: Sequence[int]) -> State:
    """Zero the LSTM states of ``slots`` of one row (agents that just entered)."""
    out = tuple(s.clone() for s in state)
    for s in out:
        s[row, list(slots)] = 0.0
    return out  # type: ignore[return-value]
