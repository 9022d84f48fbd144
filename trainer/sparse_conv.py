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

:class:`GridForward` is the PPO update's forward of the paper's grid networks built on it: the
policy's and the value network's first convolutions as one sparse one, the rest the modules' own.
"""

from __future__ import annotations

from typing import Any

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

    def entries(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, columns, values) of :meth:`matrix`, sorted by row then column."""
        _, height, width = self.shape
        start, end = self._start[idx], self._end[idx]
        lengths = end - start
        total = int(lengths.sum())
        offsets = np.cumsum(lengths) - lengths
        pos = np.repeat(start - offsets, lengths) + np.arange(total)
        rows = np.repeat(np.arange(len(idx)), lengths) * (height * width) + self._row[pos]
        return rows, self._col[pos], self._val[pos]

    def matrix(self, idx: np.ndarray) -> torch.Tensor:
        """The sparse im2col matrix of the dynamic cells of samples ``idx``: (len(idx)·H·W, C·k·k)."""
        channels, height, width = self.shape
        rows, cols, vals = self.entries(idx)
        return torch.sparse_coo_tensor(torch.from_numpy(np.stack([rows, cols])), torch.from_numpy(vals),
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


class StackedSparseConvolution:
    """:class:`SparseConvolution` for K seeds at once, each with its own rollout and filters.

    One sparse product serves every seed: seed ``s``'s rows are its samples' and its columns are
    offset by ``s·C·k·k``, so the stacked filters ``(K·C·k·k, O)`` meet each row with its own
    seed's; the static parts are one grouped convolution of K single images.
    """

    def __init__(self, rollouts: list[np.ndarray | None], kernel: int) -> None:
        live = [r for r in rollouts if r is not None]
        self.shape = live[0].shape[1:]
        self.kernel = kernel
        self.seeds = [None if r is None else SparseConvolution(r, kernel) for r in rollouts]
        zero = torch.zeros((1, *self.shape))
        self.static = torch.cat([zero if s is None else s.static for s in self.seeds], 1)

    def __call__(self, idx: np.ndarray, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """Seed s's ``conv2d(rollout_s[idx[s]], weight[s], bias[s], padding=k // 2)`` for every s:
        ``idx`` (K, B), ``weight`` (K, O, C, k, k), ``bias`` (K, O); the result (K, B, O, H, W)."""
        k, batch = idx.shape
        channels, height, width = self.shape
        out_channels = weight.shape[1]
        cells, taps = height * width, channels * self.kernel ** 2
        parts = [(r + s * batch * cells, c + s * taps, v)
                 for s, conv in enumerate(self.seeds) if conv is not None
                 for r, c, v in [conv.entries(idx[s])]]
        rows, cols, vals = (np.concatenate([p[i] for p in parts]) for i in range(3))
        matrix = torch.sparse_coo_tensor(torch.from_numpy(np.stack([rows, cols])), torch.from_numpy(vals),
                                         (k * batch * cells, k * taps), is_coalesced=False,
                                         check_invariants=False)
        filters = weight.reshape(k, out_channels, taps).transpose(1, 2).reshape(k * taps, out_channels)
        dynamic = torch.sparse.mm(matrix, filters).reshape(k, batch, cells, out_channels).transpose(2, 3)
        static = functional.conv2d(self.static, weight.reshape(k * out_channels, channels, self.kernel,
                                                               self.kernel),
                                   bias.reshape(-1), padding=self.kernel // 2, groups=k)
        return dynamic.reshape(k, batch, out_channels, height, width) \
            + static.reshape(k, 1, out_channels, height, width)


class GridForward:
    """PPO's minibatch forward for the paper's grid networks, the module's function computed faster.

    The policy's and the value network's first 3×3 convolutions run as one (their filters
    concatenated) from the rollout's non-zero cells (:class:`SparseConvolution`);
    the layers after it are the modules' own. Gradients reach the same parameters, so the trained
    module and its artifact are what the plain forward would give, up to float rounding.
    """

    def __init__(self, module: Any, observations: np.ndarray) -> None:
        self.policy, self.value = module.nets["policy"], module.nets["value"]
        self.conv = SparseConvolution(observations, self.policy.conv.kernel_size[0])

    @classmethod
    def build(cls, module: Any, observations: np.ndarray) -> GridForward | None:
        """The fast forward if ``module`` is a policy/value pair with the same first convolution."""
        nets = getattr(module, "nets", {})
        if set(nets) != {"policy", "value"} or observations.ndim != 4:
            return None
        convs = [nets[name].conv for name in ("policy", "value")]
        if any(c is None for c in convs):
            return None
        p, v = convs
        k = p.kernel_size[0]
        if (p.weight.shape != v.weight.shape or p.kernel_size != (k, k) or p.padding != (k // 2, k // 2)
                or p.padding != v.padding or p.stride != (1, 1) or v.stride != (1, 1)
                or p.dilation != (1, 1) or v.dilation != (1, 1) or p.groups != 1 or v.groups != 1):
            return None
        return cls(module, observations)

    def __call__(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        policy, value = self.policy, self.value
        weight = torch.cat([policy.conv.weight, value.conv.weight])
        bias = torch.cat([policy.conv.bias, value.conv.bias])
        # One activation over both networks' feature maps (they share the spec's activation):
        # one call instead of two on strided halves (docs/training.md, "Speed").
        features = policy.act(self.conv(idx, weight, bias)).reshape(len(idx), 2, -1)
        out = {}
        for i, (name, net) in enumerate((("policy", policy), ("value", value))):
            h = features[:, i]
            for layer in net.hidden:
                h = net.act(layer(h))
            out[name] = net.output(h)
        return out
