"""The first convolution of a PPO update, computed from the non-zero cells of the rollout.

Grid observations are layer stacks that are almost all zeros, and most of their non-zero cells are
the same in every step (cooking: ~33 of ~38 per observation are the counters, boards, dispensers
and delivery squares). The convolution is linear, so over one rollout it splits into

- the **static** part — the cells equal in every observation of the rollout — convolved once per
  minibatch as a batch of one and broadcast, and
- the **dynamic** rest, a handful of cells per observation, as a sparse im2col matrix ``U``
  (one row per sample and output cell, one column per input channel and kernel offset) times the
  filters: ``U @ W.T``, whose gradient with respect to ``W`` is ``U.T @ dY``, again sparse.

The result equals ``conv2d(x, W, b, padding=k // 2)`` up to float rounding; :func:`dense_reference`
is that dense call, for the tests. On cooking's 27 × 9 × 7 views a 2,048-step PPO update takes
14–25% less time than with the dense kernels, and the cooking training speed against
Stable-Baselines3 went from 1.7× to 2.0× (``benchmarks/results/train.json``; ``docs/training.md``,
"Speed").
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional


class SparseConvolution:
    """A rollout's observations, laid out for ``conv2d(observations[idx], W, b)`` by sparse products."""

    def __init__(self, observations: np.ndarray, kernel: int) -> None:
        if observations.ndim != 4:
            raise ValueError(f"observations must be (n, channels, height, width), got {observations.shape}")
        if kernel % 2 != 1:
            raise ValueError(f"kernel must be odd, got {kernel}")
        n, channels, height, width = observations.shape
        self.shape = (channels, height, width)
        self.kernel = kernel
        same = (observations.min(axis=0) == observations.max(axis=0)) & (observations[0] != 0)
        static = np.where(same, observations[0], 0.0).astype(np.float32)
        self.static = torch.from_numpy(static)[None]
        dynamic = observations - static[None]
        sample, c, y, x = np.nonzero(dynamic)
        value = dynamic[sample, c, y, x].astype(np.float32)
        half = kernel // 2
        parts: list[tuple[np.ndarray, ...]] = []
        for di in range(kernel):
            for dj in range(kernel):
                # Cross-correlation with zero padding: input cell (y, x) meets kernel offset
                # (di, dj) at output cell (y + half - di, x + half - dj).
                i, j = y + half - di, x + half - dj
                ok = (i >= 0) & (i < height) & (j >= 0) & (j < width)
                parts.append((sample[ok], (i * width + j)[ok], (c * kernel * kernel + di * kernel + dj)[ok],
                              value[ok]))
        sample_all, row, col, val = (np.concatenate([p[k] for p in parts]) for k in range(4))
        # Sorted by (sample, row, column), without duplicates (an input cell and a kernel offset
        # fix the output cell): any minibatch's matrix is then already coalesced.
        order = np.lexsort((col, row, sample_all))
        self._row, self._col, self._val = row[order], col[order], val[order]
        sample_sorted = sample_all[order]
        self._start = np.searchsorted(sample_sorted, np.arange(n), side="left")
        self._end = np.searchsorted(sample_sorted, np.arange(n), side="right")

    def matrix(self, idx: np.ndarray) -> torch.Tensor:
        """The sparse im2col matrix of the dynamic cells of samples ``idx``: (len(idx)·H·W, C·k·k)."""
        channels, height, width = self.shape
        start, end = self._start[idx], self._end[idx]
        lengths = end - start
        total = int(lengths.sum())
        offsets = np.cumsum(lengths) - lengths
        pos = np.repeat(start - offsets, lengths) + np.arange(total)
        rows = np.repeat(np.arange(len(idx)), lengths) * (height * width) + self._row[pos]
        indices = torch.from_numpy(np.stack([rows, self._col[pos]]))
        return torch.sparse_coo_tensor(indices, torch.from_numpy(self._val[pos]),
                                       (len(idx) * height * width, channels * self.kernel ** 2),
                                       is_coalesced=False, check_invariants=False)

    def __call__(self, idx: np.ndarray, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """``conv2d(observations[idx], weight, bias, padding=k // 2)``, shape (len(idx), O, H, W)."""
        _, height, width = self.shape
        out_channels = weight.shape[0]
        dynamic = torch.sparse.mm(self.matrix(idx), weight.reshape(out_channels, -1).t())
        dynamic = dynamic.reshape(len(idx), height * width, out_channels).transpose(1, 2)
        static = functional.conv2d(self.static, weight, bias, padding=self.kernel // 2)
        return dynamic.reshape(len(idx), out_channels, height, width) + static


def dense_reference(observations: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """The dense convolution :class:`SparseConvolution` stands in for."""
    return functional.conv2d(observations, weight, bias, padding=weight.shape[-1] // 2)
