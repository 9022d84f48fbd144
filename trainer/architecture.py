"""The paper's networks (§3.5): the spec every plan trains unless it says otherwise.

A spec says which architecture a set of weights has (:mod:`policy_store.networks`); this module
holds the trainer's choice among them, the paper's sizes, so the store stays free of training
defaults.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from policy_store.networks import SPEC_FORMAT


def paper_spec(
    kind: str,
    input_shape: Sequence[int],
    *,
    action_count: int,
    goal_count: int = 0,
    conv: bool | None = None,
    hidden: Sequence[int] = (64, 64),
    conv_channels: int = 16,
) -> dict[str, Any]:
    """The paper's network for a policy kind (§3.5): two 64-unit layers, plus one 3×3
    convolution with 16 channels on grid observations (``conv`` defaults to: the input is a grid).

    Goal-inference models are fully connected over the stacked observations (§3.3).
    """
    shape = [int(d) for d in input_shape]
    if kind == "goal_inference":
        nets = {"goal": {"architecture": "mlp", "hidden": list(hidden), "output": goal_count}}
    else:
        use_conv = len(shape) == 3 if conv is None else conv
        trunk: dict[str, Any] = {"architecture": "conv_mlp" if use_conv else "mlp",
                                 "hidden": list(hidden)}
        if use_conv:
            trunk |= {"conv_channels": conv_channels, "conv_kernel": 3}
        nets = {"policy": trunk | {"output": action_count}, "value": trunk | {"output": 1}}
    return {"format": SPEC_FORMAT, "input_shape": shape, "activation": "tanh", "networks": nets}
