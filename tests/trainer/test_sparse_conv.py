"""The sparse first convolution of PPO's update equals the dense one, values and gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_store.networks import parse_spec
from trainer.architecture import paper_spec
from trainer.ppo import PPOConfig, Rollout, init_network, update
from trainer.sparse_conv import GridForward, SparseConvolution, dense_reference


def _observations(n: int, shape: tuple[int, int, int], seed: int) -> np.ndarray:
    """Sparse layer stacks: a fixed "map" in every sample plus a few moving cells of any value."""
    rng = np.random.default_rng(seed)
    base = (rng.random(shape) < 0.1).astype(np.float32)
    obs = np.repeat(base[None], n, axis=0)
    moving = rng.random((n, *shape)) < 0.02
    obs[moving] = rng.choice([1.0, 0.5, 2.0], size=int(moving.sum())).astype(np.float32)
    obs[:, 0, 0, 0] = rng.random(n).astype(np.float32)  # a corner cell that changes every step
    return obs


@pytest.mark.parametrize(("kernel", "shape"), [(3, (27, 9, 7)), (3, (4, 8, 8)), (5, (3, 6, 5))])
def test_equals_the_dense_convolution_and_its_gradients(kernel: int, shape: tuple[int, int, int]) -> None:
    obs = _observations(64, shape, seed=kernel)
    conv = SparseConvolution(obs, kernel)
    torch.manual_seed(0)
    weight = torch.randn(8, shape[0], kernel, kernel, requires_grad=True)
    bias = torch.randn(8, requires_grad=True)
    idx = np.array([5, 0, 63, 17, 17, 40])  # any order, repeats allowed (as in a minibatch)
    sparse = conv(idx, weight, bias)
    dense = dense_reference(torch.from_numpy(obs[idx]), weight, bias)
    assert sparse.shape == dense.shape == (6, 8, shape[1], shape[2])
    torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-5)
    upstream = torch.randn_like(dense)
    g_sparse = torch.autograd.grad((sparse * upstream).sum(), [weight, bias])
    g_dense = torch.autograd.grad((dense * upstream).sum(), [weight, bias])
    for a, b in zip(g_sparse, g_dense, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_an_all_static_rollout_and_bad_shapes() -> None:
    obs = np.repeat(_observations(1, (2, 4, 4), seed=1), 10, axis=0)  # nothing moves: all static
    conv = SparseConvolution(obs, 3)
    weight, bias = torch.randn(3, 2, 3, 3), torch.randn(3)
    torch.testing.assert_close(conv(np.arange(10), weight, bias),
                               dense_reference(torch.from_numpy(obs), weight, bias))
    with pytest.raises(ValueError, match="observations must be"):
        SparseConvolution(obs[0], 3)
    with pytest.raises(ValueError, match="kernel must be odd"):
        SparseConvolution(obs, 2)


def test_a_ppo_update_through_it_matches_the_module_forward(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = parse_spec(paper_spec("task", (27, 9, 7), action_count=5))
    rng = np.random.default_rng(0)
    n = 300
    rollout = Rollout(_observations(n, (27, 9, 7), seed=3), rng.integers(0, 5, n),
                      np.full(n, -1.6, np.float32), rng.standard_normal(n).astype(np.float32),
                      rng.standard_normal(n).astype(np.float32))
    config = PPOConfig(update_epochs=2)

    def trained(fast: bool) -> tuple[torch.nn.Module, dict[str, float]]:
        module = init_network(spec, 0)
        if fast:
            assert GridForward.build(module, rollout.observations) is not None
        else:
            monkeypatch.setattr(GridForward, "build", classmethod(lambda cls, m, o: None))
        optimizer = torch.optim.Adam(module.parameters(), lr=3e-4, eps=1e-5, weight_decay=1e-4, fused=True)
        stats = update(module, optimizer, rollout, config, 0.05, torch.Generator().manual_seed(0))
        return module, stats

    fast, fast_stats = trained(True)
    plain, plain_stats = trained(False)
    for a, b in zip(fast.parameters(), plain.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert fast_stats == pytest.approx(plain_stats, rel=1e-4, abs=1e-6)
    start = init_network(spec, 0).parameters()
    moved = max((a - b).abs().max().item() for a, b in zip(fast.parameters(), start, strict=True))
    assert moved > 1e-4  # the update did move them


def test_only_paper_grid_pairs_take_the_fast_path() -> None:
    mlp = init_network(parse_spec(paper_spec("task", (4, 10, 10), action_count=5, conv=False)), 0)
    assert GridForward.build(mlp, np.zeros((3, 4, 10, 10), np.float32)) is None
    grid = init_network(parse_spec(paper_spec("task", (4, 8, 8), action_count=6)), 0)
    assert GridForward.build(grid, np.zeros((3, 4, 8, 8), np.float32)) is not None
