"""Entropy-based blending of a task policy with interaction policies (the paper's §3.4, eqs. 5–9).

Pure math on plain arrays; DESIGN.md, "The blending rule", fixes it exactly:

- ``w_t = 1 − H(π_t) / log|A|``                                  (eq. 8; the task weight)
- ``u_{i,g} = p_i(g) · JSD(π_t, π_{i,g})``, the Jensen–Shannon *distance* with base-2 logs,
  in [0, 1]                                                      (eq. 9)
- ``ŵ_{i,g} = u_{i,g} / Σ_{j,k} u_{j,k}``; no others or ``Σ u = 0`` → the result is ``π_t``
- ``log π_c = w_t log π_t + (1 − w_t) Σ_{i,g} ŵ_{i,g} log π_{i,g}`` + const, normalised
  (eqs. 6–7: a product of experts, summed in log space)

Mode ``equal`` (the ablation of Fig. 11): ``w_t = 0.5``, ``u_{i,g} = p_i(g)``. Mode ``task``:
``π_c = π_t``. When there are no interaction terms the task weight reported is 1.

The core works on log-probabilities (``log_softmax`` of logits, as the engine has them);
:func:`blend` takes probabilities, clamped at 1e-12 before the log.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

PROB_FLOOR = 1e-12
_LN2 = float(np.log(2.0))


class Mode(StrEnum):
    """How the task and interaction policies are weighted."""

    ENTROPY = "entropy"
    EQUAL = "equal"
    TASK = "task"


@dataclass(frozen=True)
class Blend:
    """The blended distribution and the weights that made it."""

    probs: np.ndarray
    """π_c, shape (A,) (or (B, A) batched)."""
    task_weight: float | np.ndarray
    """w_t as applied (1 when no interaction term contributed)."""
    interaction_weights: np.ndarray
    """ŵ, shape (n, G) (or (B, n, G)); zeros when no interaction term contributed."""


def normalized_entropy(logp: np.ndarray) -> np.ndarray:
    """H(π) / log|A| over the last axis, in [0, 1]. ``logp`` must be finite (see the module doc)."""
    h = -np.einsum("...a,...a->...", np.exp(logp), logp)
    return np.clip(h / np.log(logp.shape[-1]), 0.0, 1.0)


def js_distance(logp: np.ndarray, logq: np.ndarray) -> np.ndarray:
    """Jensen–Shannon distance (base 2, in [0, 1]) over the last axis, broadcasting.

    Log-probabilities must be finite: they come from a log-softmax of finite logits, or from
    probabilities clamped at PROB_FLOOR, so no 0·log 0 terms need masking.
    """
    p, q = np.exp(logp), np.exp(logq)
    logm = np.logaddexp(logp, logq) - _LN2
    divergence = 0.5 * ((p * (logp - logm)).sum(axis=-1) + (q * (logq - logm)).sum(axis=-1)) / _LN2
    return np.sqrt(np.clip(divergence, 0.0, 1.0))


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """Numerically stable log-softmax over the last axis."""
    z = logits - np.max(logits, axis=-1, keepdims=True)
    return z - np.log(np.sum(np.exp(z), axis=-1, keepdims=True))


def blend_log_batch(
    task_logp: np.ndarray,
    interaction_logp: np.ndarray,
    goal_probs: np.ndarray,
    mode: Mode | str = Mode.ENTROPY,
    others_mask: np.ndarray | None = None,
) -> Blend:
    """The rule for B steps at once.

    task_logp (B, A); interaction_logp (B, n, G, A); goal_probs (B, n, G); ``others_mask``
    (B, n) marks which of the n slots hold a real agent (padding for steps with fewer others).
    """
    mode = Mode(mode)
    task_logp = np.asarray(task_logp, dtype=np.float64)
    interaction_logp = np.asarray(interaction_logp, dtype=np.float64)
    goal_probs = np.asarray(goal_probs, dtype=np.float64)
    batch, n = task_logp.shape[0], interaction_logp.shape[1]
    goals = interaction_logp.shape[2]
    if others_mask is not None:
        goal_probs = goal_probs * np.asarray(others_mask, dtype=np.float64)[:, :, None]

    if mode is Mode.TASK or n == 0 or goals == 0:
        u = np.zeros((batch, n, goals))
        w_t = np.ones(batch)
    elif mode is Mode.EQUAL:
        u = goal_probs
        w_t = np.full(batch, 0.5)
    else:
        w_t = 1.0 - normalized_entropy(task_logp)
        u = goal_probs * js_distance(task_logp[:, None, None, :], interaction_logp)

    total = u.reshape(batch, -1).sum(axis=1)
    active = total > 0
    w_hat = np.divide(u, total[:, None, None], out=np.zeros_like(u), where=active[:, None, None])
    w_t = np.where(active, w_t, 1.0)
    weighted = np.einsum("bng,bnga->ba", w_hat, interaction_logp)  # Σ_{i,g} ŵ_{i,g} log π_{i,g}
    mixed = w_t[:, None] * task_logp + (1.0 - w_t)[:, None] * weighted
    probs = np.exp(log_softmax(mixed))
    return Blend(probs, w_t, w_hat)


def blend_log(
    task_logp: np.ndarray,
    interaction_logp: np.ndarray,
    goal_probs: np.ndarray,
    mode: Mode | str = Mode.ENTROPY,
) -> Blend:
    """The rule for one step: task_logp (A,), interaction_logp (n, G, A), goal_probs (n, G).

    The same arithmetic as :func:`blend_log_batch` without the batch axis and masks — this runs
    on every served request, where each numpy call costs microseconds (the tests hold the two
    forms equal).
    """
    mode = Mode(mode)
    task_logp = np.asarray(task_logp, dtype=np.float64)
    interaction_logp = np.asarray(interaction_logp, dtype=np.float64)
    actions = task_logp.shape[-1]
    if interaction_logp.ndim != 3:
        interaction_logp = interaction_logp.reshape(0, 0, actions)
    n, goals = interaction_logp.shape[:2]
    task_probs = np.exp(task_logp)
    if mode is Mode.TASK or n == 0 or goals == 0:
        return Blend(task_probs, 1.0, np.zeros((n, goals)))
    goal_probs = np.asarray(goal_probs, dtype=np.float64).reshape(n, goals)
    if mode is Mode.EQUAL:
        u, task_weight = goal_probs, 0.5
    else:
        entropy = -float(task_probs @ task_logp) / np.log(actions)
        task_weight = 1.0 - min(max(entropy, 0.0), 1.0)
        logm = np.logaddexp(task_logp, interaction_logp) - _LN2
        divergence = ((task_probs * (task_logp - logm)).sum(-1)
                      + (np.exp(interaction_logp) * (interaction_logp - logm)).sum(-1)) * (0.5 / _LN2)
        u = goal_probs * np.sqrt(np.clip(divergence, 0.0, 1.0))
    total = float(u.sum())
    if total <= 0.0:
        return Blend(task_probs, 1.0, np.zeros((n, goals)))
    w_hat = u / total
    mixed = task_weight * task_logp + (1.0 - task_weight) * np.einsum("ng,nga->a", w_hat, interaction_logp)
    mixed = np.exp(mixed - mixed.max())
    return Blend(mixed / mixed.sum(), task_weight, w_hat)


def _safe_log(probs: np.ndarray) -> np.ndarray:
    return np.log(np.clip(np.asarray(probs, dtype=np.float64), PROB_FLOOR, None))


def blend(
    task_probs: np.ndarray,
    interaction_probs: np.ndarray,
    goal_probs: np.ndarray,
    mode: Mode | str = Mode.ENTROPY,
) -> Blend:
    """The rule on probabilities: task_probs (A,), interaction_probs (n, G, A), goal_probs (n, G).

    Probabilities are clamped at 1e-12 before the log (callers may send exact zeros).
    """
    return blend_log(_safe_log(task_probs), _safe_log(interaction_probs), goal_probs, mode)


def blend_batch(
    task_probs: np.ndarray,
    interaction_probs: np.ndarray,
    goal_probs: np.ndarray,
    mode: Mode | str = Mode.ENTROPY,
    others_mask: np.ndarray | None = None,
) -> Blend:
    """:func:`blend` for B steps: (B, A), (B, n, G, A), (B, n, G), optional mask (B, n)."""
    return blend_log_batch(_safe_log(task_probs), _safe_log(interaction_probs), goal_probs, mode,
                           others_mask)
