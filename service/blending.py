"""Entropy-based blending of a task policy with interaction policies (the paper's §3.4, eqs. 5–9).

Pure math on plain arrays; the rule, as docs/service.md ("The blending rule") states it:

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

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

PROB_FLOOR = 1e-12
_LN2 = math.log(2.0)
_LOG_RATIO_SAFE = -700.0  # task log-probabilities above this keep q/p finite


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

    The rule of :func:`blend_log_batch` without the batch axis and masks; it runs
    :func:`blend_log_columns` on the interaction terms as columns (the tests hold the two
    forms equal).
    """
    t = np.asarray(task_logp, dtype=np.float64)
    x = np.asarray(interaction_logp, dtype=np.float64)
    actions = t.shape[-1]
    if x.ndim != 3:
        x = x.reshape(0, 0, actions)
    n, goals = x.shape[:2]
    gp = np.asarray(goal_probs, dtype=np.float64).reshape(n * goals)
    probs, task_weight, w_hat = blend_log_columns(t, x.reshape(n * goals, actions).T, gp, mode)
    return Blend(np.array(probs), task_weight, w_hat.reshape(n, goals))


def blend_log_columns(
    task_logp: np.ndarray,
    interaction_logp: np.ndarray,
    goal_probs: np.ndarray,
    mode: Mode | str = Mode.ENTROPY,
) -> tuple[list[float], float, np.ndarray]:
    """The rule for one step with the K = n·G interaction terms as columns, in any order.

    task_logp (A,); interaction_logp (A, K), column k one agent's policy for one goal;
    goal_probs (K,) that agent's probability of that goal, in the same order. Returns π_c as a
    list of |A| floats, w_t and ŵ (K,).

    Action-major is what the engine's forward passes give (one log-softmax down the columns of
    all of a step's logits) and makes every sum over actions a sum of a few long rows. This runs
    on every served request right after the forward passes have pushed numpy out of the CPU's
    caches, where each numpy call costs several microseconds: it makes as few as it can, and
    does the |A|-sized arithmetic in Python floats.
    """
    mode = mode if isinstance(mode, Mode) else Mode(mode)
    t, x = task_logp, interaction_logp
    k = x.shape[1]
    tl = t.tolist()
    if mode is Mode.TASK or k == 0:
        return [math.exp(v) for v in tl], 1.0, np.zeros(k)
    if mode is Mode.EQUAL:
        u, task_weight = goal_probs, 0.5
    else:
        p = np.exp(t)
        entropy = -sum(a * b for a, b in zip(p.tolist(), tl, strict=True)) / math.log(len(tl))
        task_weight = 1.0 - min(max(entropy, 0.0), 1.0)
        # JSD² in nats is ½(KL(p‖m) + KL(q‖m)), m = ½(p + q). With d = log q − log p and
        # s = log(m / p) = log(1 + q/p) − log 2: KL(p‖m) = −Σ p·s and KL(q‖m) = Σ q·(d − s), so
        # the sum is Σ q·d − (p + q)·s — exactly 0 where q = p (d = s = 0), as it must be.
        pc = p[:, None]
        d = x - t[:, None]
        q = np.exp(x)
        # log1p(q/p) is several times cheaper than logaddexp(0, d); q/p ≤ e^700 cannot overflow,
        # and a task probability below e^-700 (absurd logits) takes the overflow-free form.
        s = np.log1p(q / pc) if min(tl) > _LOG_RATIO_SAFE else np.logaddexp(0.0, d)
        s -= _LN2
        d *= q
        q += pc
        q *= s
        d -= q
        divergence = np.add.reduce(d, axis=0)
        divergence *= 0.5 / _LN2  # base 2
        u = goal_probs * np.sqrt(divergence.clip(0.0, 1.0, out=divergence), out=divergence)
    total = float(u.sum())
    if total <= 0.0:
        return [math.exp(v) for v in tl], 1.0, np.zeros(k)
    w_hat = u / total
    mixed = [task_weight * a + (1.0 - task_weight) * b
             for a, b in zip(tl, (x @ w_hat).tolist(), strict=True)]
    top = max(mixed)
    expo = [math.exp(v - top) for v in mixed]
    norm = math.fsum(expo)
    return [v / norm for v in expo], task_weight, w_hat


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
