"""The torch module of a network spec: the reference forward, whose weights the artifact holds.

:func:`build_module` builds the ``nn.Module`` whose ``state_dict`` keys are exactly
:func:`~policy_store.networks.spec.expected_tensors`; training optimises it, and every other
forward of the spec (numpy, stacked, ONNX) is tested against it.
"""

from __future__ import annotations

from typing import Any

from policy_store.errors import InvalidInputError
from policy_store.networks.spec import NetworkSpec, SubnetSpec


def build_module(spec: NetworkSpec) -> Any:
    """The torch module for ``spec``; its ``state_dict`` keys are exactly ``expected_tensors``."""
    import torch
    from torch import nn

    if any(n.architecture == "gpl" for n in spec.networks.values()):
        raise InvalidInputError("spec: a gpl network is built by trainer.gpl.GPLNetwork, not here",
                                "spec.networks")
    act: type[nn.Module] = nn.Tanh if spec.activation == "tanh" else nn.ReLU

    class Subnet(nn.Module):
        def __init__(self, net: SubnetSpec) -> None:
            super().__init__()
            width = spec.input_size
            self.conv: nn.Module | None = None
            if net.architecture == "conv_mlp":
                c, h, w = spec.input_shape
                self.conv = nn.Conv2d(c, net.conv_channels, net.conv_kernel,
                                      padding=net.conv_kernel // 2)
                width = net.conv_channels * h * w
            layers = []
            for size in net.hidden:
                layers.append(nn.Linear(width, size))
                width = size
            self.hidden = nn.ModuleList(layers)
            self.output = nn.Linear(width, net.output)
            self.act = act()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            batch = x.shape[0]
            if self.conv is not None:
                x = self.act(self.conv(x.reshape(batch, *spec.input_shape)))
            x = x.reshape(batch, -1)
            for layer in self.hidden:
                x = self.act(layer(x))
            return self.output(x)

    class SpecNetwork(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.nets = nn.ModuleDict({n: Subnet(s) for n, s in spec.networks.items()})

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            return {name: net(x) for name, net in self.nets.items()}

        def state_dict_for_artifact(self) -> dict[str, torch.Tensor]:
            """Tensors named as the artifact format names them (no 'nets.' prefix)."""
            return {k.removeprefix("nets."): v.detach().contiguous()
                    for k, v in self.state_dict().items()}

        def load_artifact_tensors(self, tensors: dict[str, Any]) -> None:
            """Take tensors named as in the artifact (numpy arrays or torch tensors) as parameters.

            The tensors are assigned, not copied: no parallel copy kernels (slow on a busy
            machine) and no second buffer.
            """
            state = {f"nets.{k}": torch.as_tensor(v) for k, v in tensors.items()}
            self.load_state_dict(state, strict=True, assign=True)

    return SpecNetwork()


def build_loaded_module(spec: NetworkSpec, tensors: dict[str, Any]) -> Any:
    """The module for ``spec`` holding ``tensors``, built without a throw-away random init."""
    import torch

    with torch.device("meta"):
        module = build_module(spec)
    module.load_artifact_tensors(tensors)
    return module.eval()
