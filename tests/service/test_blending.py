"""The blending rule against hand-worked examples, an independent reference and its invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from service.blending import blend, blend_batch, js_distance, normalized_entropy


def _reference_jsd(p: list[float], q: list[float]) -> float:
    """JSD distance written out term by term, base 2."""
    m = [(a + b) / 2 for a, b in zip(p, q, strict=True)]
    kl = lambda x, y: sum(a * math.log2(a / b) for a, b in zip(x, y, strict=True) if a > 0)  # noqa: E731
    return math.sqrt(0.5 * kl(p, m) + 0.5 * kl(q, m))


def _reference_blend(task: list[float], inter: list[list[list[float]]], gp: list[list[float]]
                     ) -> tuple[list[float], float]:
    """The rule of docs/service.md ("The blending rule") with loops and math.log, for comparison."""
    a = len(task)
    h = -sum(p * math.log(p) for p in task if p > 0) / math.log(a)
    w_t = 1 - h
    u = [[gp[i][g] * _reference_jsd(task, inter[i][g]) for g in range(len(gp[i]))]
         for i in range(len(gp))]
    total = sum(map(sum, u))
    if total == 0:
        return task, 1.0
    logits = []
    for k in range(a):
        mix = sum(u[i][g] / total * math.log(inter[i][g][k])
                  for i in range(len(gp)) for g in range(len(gp[i])))
        logits.append(w_t * math.log(task[k]) + (1 - w_t) * mix)
    z = sum(math.exp(x) for x in logits)
    return [math.exp(x) / z for x in logits], w_t


def test_a_uniform_task_policy_hands_over_to_the_interaction_policy() -> None:
    # H(π_t) = log 2 → w_t = 0, and one interaction term → π_c = π_{1,g} exactly.
    b = blend(np.array([0.5, 0.5]), np.array([[[0.9, 0.1]]]), np.array([[1.0]]))
    assert b.task_weight == pytest.approx(0.0)
    np.testing.assert_allclose(b.probs, [0.9, 0.1])
    np.testing.assert_allclose(b.interaction_weights, [[1.0]])


def test_a_certain_task_policy_keeps_its_action() -> None:
    b = blend(np.array([1.0, 0.0, 0.0]), np.array([[[0.0, 1.0, 0.0]]]), np.array([[1.0]]))
    assert b.task_weight > 1 - 1e-9
    assert b.probs[0] > 1 - 1e-6


def test_equal_mode_is_the_geometric_mean() -> None:
    # log π_c = ½ log [.8,.2] + ½ log [.2,.8] = ½ log [.16,.16] → uniform.
    b = blend(np.array([0.8, 0.2]), np.array([[[0.2, 0.8]]]), np.array([[1.0]]), "equal")
    assert b.task_weight == 0.5
    np.testing.assert_allclose(b.probs, [0.5, 0.5])


def test_no_others_or_no_disagreement_returns_the_task_policy() -> None:
    task = np.array([0.6, 0.3, 0.1])
    for inter, gp in [(np.zeros((0, 4, 3)), np.zeros((0, 4))),
                      (np.array([[task, task]]), np.array([[0.5, 0.5]]))]:
        b = blend(task, inter, gp)
        np.testing.assert_allclose(b.probs, task)
        assert b.task_weight == 1.0
        assert not b.interaction_weights.any()
    np.testing.assert_allclose(blend(task, np.array([[[0.1, 0.1, 0.8]]]), np.array([[1.0]]),
                                     "task").probs, task)


def test_jsd_and_entropy_bounds() -> None:
    assert float(js_distance(np.log([1.0, 1e-300]), np.log([1e-300, 1.0]))) == pytest.approx(1.0)
    assert float(js_distance(np.log([0.3, 0.7]), np.log([0.3, 0.7]))) == 0.0
    assert float(normalized_entropy(np.log(np.full(5, 0.2)))) == pytest.approx(1.0)
    p, q = [0.1, 0.2, 0.7], [0.5, 0.25, 0.25]
    assert float(js_distance(np.log(p), np.log(q))) == pytest.approx(_reference_jsd(p, q))


def test_matches_the_reference_on_a_worked_case() -> None:
    task = [0.7, 0.1, 0.1, 0.05, 0.05]
    inter = [[[0.05, 0.05, 0.1, 0.1, 0.7], [0.2] * 5], [[0.1, 0.6, 0.1, 0.1, 0.1], task]]
    gp = [[0.6, 0.4], [0.25, 0.75]]
    want, w_t = _reference_blend(task, inter, gp)
    b = blend(np.array(task), np.array(inter), np.array(gp))
    np.testing.assert_allclose(b.probs, want, rtol=1e-10)
    assert b.task_weight == pytest.approx(w_t)
    # The second agent's second goal agrees with the task: it gets no weight.
    assert b.interaction_weights[1, 1] == 0.0
    assert b.interaction_weights.sum() == pytest.approx(1.0)


def test_caller_zeros_are_clamped_not_propagated() -> None:
    b = blend(np.array([0.5, 0.5, 0.0]), np.array([[[0.0, 0.0, 1.0]]]), np.array([[1.0]]))
    assert np.isfinite(b.probs).all() and b.probs.sum() == pytest.approx(1.0)


def test_batched_with_padding_equals_one_step_at_a_time() -> None:
    rng = np.random.default_rng(0)
    batch, n, goals, a = 6, 3, 4, 5
    task = rng.dirichlet(np.ones(a), size=batch)
    inter = rng.dirichlet(np.ones(a), size=(batch, n, goals))
    gp = rng.dirichlet(np.ones(goals), size=(batch, n))
    present = np.array([3, 0, 1, 2, 3, 1])
    mask = np.arange(n)[None, :] < present[:, None]
    for mode in ("entropy", "equal", "task"):
        out = blend_batch(task, inter, gp, mode, others_mask=mask)
        for b in range(batch):
            k = present[b]
            one = blend(task[b], inter[b, :k], gp[b, :k], mode)
            np.testing.assert_allclose(out.probs[b], one.probs, rtol=1e-12)
            assert out.task_weight[b] == pytest.approx(one.task_weight)  # type: ignore[index]
            np.testing.assert_allclose(out.interaction_weights[b, :k], one.interaction_weights)


_dist = arrays(np.float64, 4, elements=st.floats(0.0, 1.0)).map(
    lambda x: (x + 1e-3) / (x + 1e-3).sum())


@settings(max_examples=200, deadline=None)
@given(task=_dist, i1=_dist, i2=_dist, share=st.floats(0.0, 1.0),
       mode=st.sampled_from(["entropy", "equal"]))
def test_invariants(task: np.ndarray, i1: np.ndarray, i2: np.ndarray, share: float, mode: str
                    ) -> None:
    b = blend(task, np.array([[i1, i2]]), np.array([[share, 1 - share]]), mode)
    assert b.probs.min() >= 0 and b.probs.sum() == pytest.approx(1.0)
    assert 0.0 <= b.task_weight <= 1.0
    assert b.interaction_weights.sum() == pytest.approx(1.0) or not b.interaction_weights.any()
    # When every expert prefers the same action, so does the blend.
    if task.argmax() == i1.argmax() == i2.argmax() and min(
            np.sort(x)[-1] - np.sort(x)[-2] for x in (task, i1, i2)) > 1e-6:
        assert b.probs.argmax() == task.argmax()
