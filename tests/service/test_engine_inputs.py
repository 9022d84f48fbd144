"""The engine takes observations as lists or as any float array — strided, read-only — alike."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from service.engine import Engine
from service.schema import ActRequest, OtherAgent


def _obs(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 1, 18).astype(np.float32)


def test_arrays_of_any_layout_answer_as_lists_do(engine: Engine) -> None:
    def request(view: Any, own: Any) -> ActRequest:
        return ActRequest("toy", "red", view, [
            OtherAgent("a", own, history=[own, own, own]),
            OtherAgent("b", _obs(2).tolist(), goal_probs={"red": 0.5, "blue": 0.5})],
            sample=False)

    want = engine.act(request(_obs(0).tolist(), _obs(1).tolist()))
    reversed_view = np.ascontiguousarray(_obs(0)[::-1])[::-1]  # negative strides
    read_only = _obs(1)
    read_only.setflags(write=False)
    doubled = np.repeat(_obs(0), 2)[::2]  # a strided view
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torch on read-only arrays
        for view, own in ((reversed_view, read_only), (doubled, _obs(1).astype(np.float64))):
            got = engine.act(request(view, own))
            np.testing.assert_allclose(got.probs, want.probs, rtol=1e-6)
            assert got.others[0].goal_probs == want.others[0].goal_probs
