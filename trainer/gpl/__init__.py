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

It imports the store's network specs and numpy forward, the environments and the trainer's
config; nothing of the service.
"""

from trainer.gpl.config import LEARNER, OBSERVATIONS, TURNOVERS, GPLConfig, State, gpl_spec
from trainer.gpl.learn import GPLResult, teammate_actions, train_gpl
from trainer.gpl.network import GPLNetwork, GPLOutput, joint_q, load_network, marginal_q
from trainer.gpl.play import BASELINES, GPLActor, open_episodes, open_returns
from trainer.gpl.world import OpenForaging

__all__ = ["BASELINES", "LEARNER", "OBSERVATIONS", "TURNOVERS", "GPLActor", "GPLConfig", "GPLNetwork",
           "GPLOutput", "GPLResult", "OpenForaging", "State", "gpl_spec", "joint_q", "load_network",
           "marginal_q", "open_episodes", "open_returns", "teammate_actions", "train_gpl"]
