"""Many policies of one architecture evaluated as one stacked forward pass.

The interaction policies of an environment share a spec; stacking their weights turns G module
calls into one batched matmul per layer (``baddbmm``) — every goal × every other agent at once.
Their convolutions need no grouping: each goal's filters read the same observation, so the G
filter banks are concatenated into one convolution of G·C_out output channels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from policy_store.networks import NetworkSpec


class StackedPolicies:
    """The ``head`` sub-network of G policies with identical specs, as stacked tensors."""

    def __init__(self, spec: NetworkSpec, tensors: Sequence[dict[str, np.ndarray]], head: str) -> None:
        if not tensors:
            raise ValueError("nothing to stack")
        net = spec.networks[head]
        self.spec, self.head, self.count = spec, head, len(tensors)
        self.activation = torch.tanh if spec.activation == "tanh" else torch.relu

        def stack(name: str) -> torch.Tensor:
            return torch.from_numpy(np.stack([t[f"{head}.{name}"] for t in tensors]))

        self.conv_weight: torch.Tensor | None = None
        self.conv_bias: torch.Tensor | None = None
        if net.architecture == "conv_mlp":
            w = stack("conv.weight")  # (G, C_out, C, k, k)
            self.conv_weight = w.reshape(-1, *w.shape[2:]).contiguous()
            self.conv_bias = stack("conv.bias").reshape(-1).contiguous()
            self.conv_padding = net.conv_kernel // 2
            self.conv_channels = net.conv_channels
        # Layers as (G, in, out) so that x (G, B, in) @ W gives (G, B, out).
        self.layers: list[tuple[torch.Tensor, torch.Tensor]] = []
        for i in range(len(net.hidden)):
            self.layers.append(self._layer(stack(f"hidden.{i}.weight"), stack(f"hidden.{i}.bias")))
        self.output = self._layer(stack("output.weight"), stack("output.bias"))
        # An MLP's first layer reads the same observation for every policy: one GEMM against the
        # G weight matrices side by side, (in, G·out), instead of G small batched products.
        self.shared_first: tuple[torch.Tensor, torch.Tensor] | None = None
        if self.conv_weight is None and self.layers:
            weight, bias = self.layers.pop(0)  # (G, in, out), (G, 1, out)
            self.shared_first = (weight.permute(1, 0, 2).reshape(weight.shape[1], -1).contiguous(),
                                 bias.reshape(-1).contiguous())
        self.nbytes = sum(t.numel() * t.element_size() for t in self._tensors())

    @staticmethod
    def _layer(weight: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return weight.transpose(1, 2).contiguous(), bias.unsqueeze(1).contiguous()

    def _tensors(self) -> list[torch.Tensor]:
        pairs = [*self.layers, self.output] + ([self.shared_first] if self.shared_first else [])
        out = [t for pair in pairs for t in pair]
        if self.conv_weight is not None and self.conv_bias is not None:
            out += [self.conv_weight, self.conv_bias]
        return out

    @torch.inference_mode()
    def forward_shared(self, x: torch.Tensor) -> torch.Tensor:
        """Every policy on the same B observations: x (B, *input) → logits (G, B, out)."""
        return self.forward(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward_shared` without a grad mode of its own: the stacked tensors never
        require grad, so for an input that does not either no graph is recorded (the engine's
        inputs come from numpy)."""
        batch = x.shape[0]
        if self.conv_weight is not None:
            h = self.activation(torch.nn.functional.conv2d(
                x.reshape(batch, *self.spec.input_shape), self.conv_weight, self.conv_bias,
                padding=self.conv_padding))
            # (B, G·C_out, H, W) → (G, B, C_out·H·W), channel-major as the single module flattens.
            h = h.reshape(batch, self.count, -1).transpose(0, 1)
        elif self.shared_first is not None:
            weight, bias = self.shared_first
            h = self.activation(torch.addmm(bias, x.reshape(batch, -1), weight))  # (B, G·out)
            h = h.reshape(batch, self.count, -1).transpose(0, 1)
        else:
            h = x.reshape(1, batch, -1).expand(self.count, batch, -1)
        for weight, bias in self.layers:
            h = self.activation(torch.baddbmm(bias, h, weight))
        weight, bias = self.output
        return torch.baddbmm(bias, h, weight)
