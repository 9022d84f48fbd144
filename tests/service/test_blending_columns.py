"""The served form of the rule (action-major columns) against the batched form, edge cases."""

from __future__ import annotations

import numpy as np

from service.blending import blend_log, blend_log_batch, blend_log_columns


def test_absurd_logits_take_the_overflow_free_form() -> None:
    # A task log-probability of -800 (q/p would overflow): the same answer as the batched form.
    task = np.array([0.0, -800.0, -1.0])
    task -= np.logaddexp.reduce(task)
    inter = np.log(np.array([[[0.2, 0.5, 0.3], [0.6, 0.2, 0.2]]]))
    gp = np.array([[0.7, 0.3]])
    one = blend_log(task, inter, gp)
    ref = blend_log_batch(task[None], inter[None], gp[None])
    assert np.isfinite(one.probs).all()
    np.testing.assert_allclose(one.probs, ref.probs[0], rtol=1e-12)
    np.testing.assert_allclose(one.interaction_weights, ref.interaction_weights[0], rtol=1e-12)


def test_columns_in_any_order_give_the_same_blend() -> None:
    rng = np.random.default_rng(3)
    n, goals, actions = 3, 4, 5
    task = np.log(rng.dirichlet(np.ones(actions)))
    inter = np.log(rng.dirichlet(np.ones(actions), size=(n, goals)))
    gp = rng.dirichlet(np.ones(goals), size=n)
    ref = blend_log_batch(task[None], inter[None], gp[None])
    # Goal-major columns (the engine's order): column j·n + i is agent i's policy for goal j.
    columns = inter.transpose(1, 0, 2).reshape(-1, actions).T
    for mode in ("entropy", "equal"):
        ref = blend_log_batch(task[None], inter[None], gp[None], mode)
        probs, task_weight, w = blend_log_columns(task, columns, gp.T.reshape(-1), mode)
        np.testing.assert_allclose(probs, ref.probs[0], rtol=1e-12)
        assert abs(task_weight - ref.task_weight[0]) < 1e-12  # type: ignore[index]
        np.testing.assert_allclose(w.reshape(goals, n).T, ref.interaction_weights[0], atol=1e-15)
    probs, task_weight, w = blend_log_columns(task, columns, gp.T.reshape(-1), "task")
    np.testing.assert_allclose(probs, np.exp(task), rtol=1e-12)
    assert task_weight == 1.0 and not w.any()
