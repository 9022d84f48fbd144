"""The numpy rollout path computes what the torch module computes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import (
    FastNetwork,
    PolicyActor,
    log_softmax,
    sample_action,
    sample_actions,
)
from trainer.architecture import paper_spec
from trainer.ppo import init_network


@pytest.mark.parametrize(("shape", "conv"), [((4, 10, 10), False), ((27, 9, 7), True), ((3, 5, 6), True),
                                             ((12,), False)])
def test_fast_forward_equals_the_torch_module(shape: tuple[int, ...], conv: bool) -> None:
    spec = parse_spec(paper_spec("task", shape, action_count=5, conv=conv))
    module = init_network(spec, seed=1)
    with torch.no_grad():  # non-zero biases too, so their layout is checked
        for p in module.parameters():
            p.add_(0.1 * torch.randn_like(p))
    fast = FastNetwork.from_module(spec, module)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.random(shape, dtype=np.float32)
        with torch.no_grad():
            out = module(torch.from_numpy(x)[None])
        np.testing.assert_allclose(fast.logits(x), out["policy"][0].numpy(), rtol=1e-4, atol=1e-5)
        assert fast.value(x) == pytest.approx(float(out["value"][0, 0]), rel=1e-4, abs=1e-5)
        logits, value = fast.logits_and_value(x)  # the shared patch matrix changes nothing
        assert np.array_equal(logits, fast.logits(x)) and value == fast.value(x)
    batch = rng.random((7, *shape), dtype=np.float32)  # the batched forward, row by row
    for name in ("policy", "value"):
        many = fast.forward_many(name, batch)
        assert many.shape == (7, 5 if name == "policy" else 1)
        for row, x in zip(many, batch, strict=True):
            np.testing.assert_allclose(row, fast.forward(name, x), rtol=1e-5, atol=1e-6)


def test_views_of_the_module_follow_in_place_updates() -> None:
    spec = parse_spec(paper_spec("task", (6,), action_count=3))
    module = init_network(spec, seed=0)
    fast = FastNetwork.from_module(spec, module)
    x = np.ones(6, dtype=np.float32)
    before = fast.value(x)
    with torch.no_grad():
        module.nets["value"].output.bias.add_(1.5)
    assert fast.value(x) == pytest.approx(before + 1.5, abs=1e-6)


def test_sampling_follows_the_softmax() -> None:
    logits = np.log(np.array([0.1, 0.6, 0.3]))
    rng = np.random.default_rng(0)
    draws = [sample_action(logits, rng) for _ in range(20_000)]
    freq = np.bincount([a for a, _ in draws], minlength=3) / len(draws)
    np.testing.assert_allclose(freq, [0.1, 0.6, 0.3], atol=0.015)
    action, logp = draws[0]
    assert logp == pytest.approx(log_softmax(logits)[action])


def test_batched_sampling_follows_each_rows_softmax_and_takes_one_draw_a_row() -> None:
    rows = np.log(np.array([[0.1, 0.6, 0.3], [0.7, 0.2, 0.1], [1 / 3, 1 / 3, 1 / 3]]))
    rng = np.random.default_rng(0)
    draws = np.stack([sample_actions(rows + 4.0, rng) for _ in range(20_000)])  # shift-invariant
    for r, row in enumerate(rows):
        freq = np.bincount(draws[:, r], minlength=3) / len(draws)
        np.testing.assert_allclose(freq, np.exp(row), atol=0.015)
    a, b = np.random.default_rng(9), np.random.default_rng(9)  # the same draws as row by row
    batched = sample_actions(np.tile(rows, (50, 1)), a)
    assert list(batched) == [sample_action(row, b)[0] for row in np.tile(rows, (50, 1))]


def test_greedy_actor_takes_the_most_probable_action() -> None:
    spec = parse_spec(paper_spec("task", (4,), action_count=3, hidden=(8,)))
    tensors = {k: v.numpy() for k, v in init_network(spec, 0).state_dict_for_artifact().items()}
    tensors["policy.output.bias"] = np.array([0.0, 5.0, 0.0], dtype=np.float32)
    actor = PolicyActor(FastNetwork(spec, tensors), np.random.default_rng(0), greedy=True)
    assert actor(np.zeros(4, dtype=np.float32)) == 1
