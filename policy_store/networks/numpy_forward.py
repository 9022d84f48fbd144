"""The fast rollout path: a numpy forward of a network spec's tensors for one observation at a time.

At batch size 1 a numpy forward costs a fraction of a torch call (bench_train measures the
rollouts); a rollout makes several such calls per env step (the learner's policy and
critic, every frozen partner, the partner's critic for the impact reward), so they all go through
:class:`FastNetwork`. The 3×3 convolution is an im2col gather (a precomputed index array into the
zero-padded input) followed by one matmul, which is exactly what ``nn.Conv2d`` with ``same``
padding computes; ``tests/policy_store/test_numpy_forward.py`` checks the outputs against the torch module.

The arrays may be views of a torch module's parameters (``from_module``): the optimiser updates
those in place, so a learner's fast network always reads the current weights without copying.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy_store.networks import NetworkSpec, SubnetSpec, expected_tensors


def im2col_index(channels: int, height: int, width: int, kernel: int) -> np.ndarray:
    """Indices into a flat zero-padded (C, H+2p, W+2p) input giving the (C·k·k, H·W) patch matrix.

    Row order (c, ky, kx) matches the layout of a torch conv weight reshaped to (out, C·k·k).
    """
    pad = kernel // 2
    ph, pw = height + 2 * pad, width + 2 * pad
    c, ky, kx = np.meshgrid(np.arange(channels), np.arange(kernel), np.arange(kernel), indexing="ij")
    y, x = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    rows = (c * ph * pw + ky * pw + kx).reshape(-1, 1)
    cols = (y * pw + x).reshape(1, -1)
    return (rows + cols).astype(np.intp)


def _relu(v: np.ndarray) -> np.ndarray:
    return np.maximum(v, 0.0)


@dataclass
class _FastSubnet:
    spec: SubnetSpec
    conv_weight: np.ndarray | None
    conv_bias: np.ndarray | None
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    index: np.ndarray | None
    padded: np.ndarray | None


class FastNetwork:
    """Batch-1 numpy forward of every sub-network of a spec (``policy``, ``value``, ``goal``)."""

    def __init__(self, spec: NetworkSpec, tensors: dict[str, Any]) -> None:
        missing = set(expected_tensors(spec)) - set(tensors)
        if missing:
            raise ValueError(f"tensors missing for the spec: {sorted(missing)}")
        self.spec = spec
        self._act = np.tanh if spec.activation == "tanh" else _relu
        self._nets: dict[str, _FastSubnet] = {}
        for name, net in spec.networks.items():
            def t(key: str, name: str = name) -> np.ndarray:
                return np.asarray(tensors[f"{name}.{key}"], dtype=np.float32)

            conv_w = conv_b = index = padded = None
            if net.architecture == "conv_mlp":
                c, h, w = spec.input_shape
                k = net.conv_kernel
                conv_w = t("conv.weight").reshape(net.conv_channels, c * k * k)
                conv_b = t("conv.bias")
                index = im2col_index(c, h, w, k)
                padded = np.zeros((c, h + 2 * (k // 2), w + 2 * (k // 2)), dtype=np.float32)
            layers = [*(f"hidden.{i}" for i in range(len(net.hidden))), "output"]
            self._nets[name] = _FastSubnet(
                net, conv_w, conv_b,
                [t(f"{layer}.weight") for layer in layers], [t(f"{layer}.bias") for layer in layers],
                index, padded,
            )

    @classmethod
    def from_module(cls, spec: NetworkSpec, module: Any) -> FastNetwork:
        """Numpy views of a torch module's parameters (no copy; they follow in-place updates)."""
        tensors = {k: v.numpy() for k, v in module.state_dict_for_artifact().items()}
        return cls(spec, tensors)

    def _patches(self, sub: _FastSubnet, observation: np.ndarray) -> np.ndarray:
        """The im2col patch matrix of one observation for ``sub``'s convolution."""
        assert sub.index is not None and sub.padded is not None
        c, h, w = self.spec.input_shape
        pad = sub.spec.conv_kernel // 2
        sub.padded[:, pad:pad + h, pad:pad + w] = np.asarray(observation, dtype=np.float32).reshape(c, h, w)
        return sub.padded.reshape(-1)[sub.index]

    def forward(self, name: str, observation: np.ndarray, patches: np.ndarray | None = None) -> np.ndarray:
        """The raw output of sub-network ``name`` for one observation (any shape, flat size fits);
        ``patches``: its im2col matrix when already gathered for another sub-network."""
        sub = self._nets[name]
        x = np.asarray(observation, dtype=np.float32)
        if sub.conv_weight is not None:
            assert sub.conv_bias is not None
            if patches is None:
                patches = self._patches(sub, x)
            x = self._act(sub.conv_weight @ patches + sub.conv_bias[:, None])
        x = x.reshape(-1)
        last = len(sub.weights) - 1
        for i, (weight, bias) in enumerate(zip(sub.weights, sub.biases, strict=True)):
            x = weight @ x + bias
            if i < last:
                x = self._act(x)
        return x

    def forward_many(self, name: str, observations: np.ndarray) -> np.ndarray:
        """The raw outputs (B, out) of sub-network ``name`` for a batch of observations (B, …);
        the same numbers as :meth:`forward` row by row, in a handful of matrix products."""
        sub = self._nets[name]
        x = np.asarray(observations, dtype=np.float32)
        b = x.shape[0]
        if sub.conv_weight is not None:
            assert sub.conv_bias is not None and sub.index is not None
            c, h, w = self.spec.input_shape
            pad = sub.spec.conv_kernel // 2
            padded = np.zeros((b, c, h + 2 * pad, w + 2 * pad), dtype=np.float32)
            padded[:, :, pad:pad + h, pad:pad + w] = x.reshape(b, c, h, w)
            patches = padded.reshape(b, -1)[:, sub.index]  # (B, c·k·k, h·w)
            x = self._act(np.matmul(sub.conv_weight, patches) + sub.conv_bias[:, None])
        x = x.reshape(b, -1)
        last = len(sub.weights) - 1
        for i, (weight, bias) in enumerate(zip(sub.weights, sub.biases, strict=True)):
            x = x @ weight.T + bias
            if i < last:
                x = self._act(x)
        return x

    def logits(self, observation: np.ndarray) -> np.ndarray:
        """Action logits of the policy head."""
        return self.forward("policy", observation)

    def value(self, observation: np.ndarray) -> float:
        """The critic's state value."""
        return float(self.forward("value", observation)[0])

    def logits_and_value(self, observation: np.ndarray) -> tuple[np.ndarray, float]:
        """:meth:`logits` and :meth:`value` of one observation; when both networks start with the
        same convolution shape, its patch matrix (the costly gather) is built once for the two."""
        policy, value = self._nets["policy"], self._nets["value"]
        patches = None
        if (policy.conv_weight is not None and value.conv_weight is not None
                and policy.spec.conv_kernel == value.spec.conv_kernel):
            patches = self._patches(policy, observation)
        return (self.forward("policy", observation, patches),
                float(self.forward("value", observation, patches)[0]))


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """Numerically stable log-probabilities of a logit vector."""
    shifted = logits - logits.max()
    return shifted - math.log(float(np.exp(shifted).sum()))


def sample_action(logits: np.ndarray, rng: np.random.Generator) -> tuple[int, float]:
    """An action drawn from softmax(logits) with one uniform draw, and its log-probability."""
    logp = log_softmax(logits)
    cdf = np.cumsum(np.exp(logp))
    action = int(np.searchsorted(cdf, rng.random() * cdf[-1], side="right"))
    action = min(action, len(logits) - 1)
    return action, float(logp[action])


def sample_actions(logits: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``logits`` (B, A), each drawn from its softmax with one uniform draw
    (B draws in all, as :func:`sample_action` row by row would take)."""
    z = logits - logits.max(-1, keepdims=True)
    cdf = np.cumsum(np.exp(z), -1)
    u = rng.random(len(logits)) * cdf[:, -1]
    chosen = (cdf <= u[:, None]).sum(-1)
    return np.minimum(chosen, logits.shape[-1] - 1).astype(np.int64)


class PolicyActor:
    """A frozen task policy acting from its observation: samples its action (MaxEnt policies are
    stochastic), or takes the most probable one with ``greedy``."""

    def __init__(self, network: FastNetwork, rng: np.random.Generator, greedy: bool = False) -> None:
        self.network = network
        self.rng = rng
        self.greedy = greedy

    def __call__(self, observation: np.ndarray) -> int:
        logits = self.network.logits(observation)
        if self.greedy:
            return int(np.argmax(logits))
        return sample_action(logits, self.rng)[0]
