"""Network specs: the tensors a spec names are exactly those its module holds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_store.errors import InvalidInputError
from policy_store.networks import build_module, expected_tensors, init_tensors, parameter_count, parse_spec
from trainer.architecture import paper_spec


@pytest.mark.parametrize(
    ("kind", "shape", "params"),
    [
        # conv 3x3x20->16 (2896) + 1008->64 (64576) + 64->64 (4160) + head: policy 325, value 65
        ("task", [20, 9, 7], 2 * (2896 + 64576 + 4160) + 325 + 65),
        # 400->64 (25664) + 64->64 (4160) per trunk, heads 5 and 1
        ("task", [400], 2 * (25664 + 4160) + 325 + 65),
        # GI: flattened 3x400 -> 64 -> 64 -> 35 goals
        ("goal_inference", [3, 400], 1200 * 64 + 64 + 4160 + 64 * 35 + 35),
    ],
)
def test_paper_networks_have_the_expected_size(kind: str, shape: list[int], params: int) -> None:
    spec = parse_spec(paper_spec(kind, shape, action_count=5, goal_count=35))
    assert parameter_count(spec) == params
    module = build_module(spec)
    names = {k.removeprefix("nets."): tuple(v.shape) for k, v in module.state_dict().items()}
    assert names == expected_tensors(spec)
    assert sum(p.numel() for p in module.parameters()) == params


def test_module_forward_matches_a_hand_written_numpy_forward() -> None:
    spec = parse_spec(paper_spec("task", [2, 3, 3], action_count=5, hidden=(8, 8),
                                 conv_channels=4))
    tensors = init_tensors(spec, seed=3)
    for k in tensors:  # non-zero biases so they are exercised too
        if k.endswith("bias"):
            tensors[k] = np.linspace(-0.5, 0.5, tensors[k].size, dtype=np.float32)
    module = build_module(spec)
    module.load_artifact_tensors(tensors)
    x = np.random.default_rng(0).standard_normal((1, 2, 3, 3)).astype(np.float32)
    got = module(torch.from_numpy(x))["policy"].detach().numpy()[0]

    w, b = tensors["policy.conv.weight"], tensors["policy.conv.bias"]
    padded = np.pad(x[0], ((0, 0), (1, 1), (1, 1)))
    conv = np.zeros((4, 3, 3), dtype=np.float32)
    for o in range(4):
        for i in range(3):
            for j in range(3):
                conv[o, i, j] = (w[o] * padded[:, i : i + 3, j : j + 3]).sum() + b[o]
    h = np.tanh(conv).reshape(-1)
    for layer in range(2):
        h = np.tanh(tensors[f"policy.hidden.{layer}.weight"] @ h
                    + tensors[f"policy.hidden.{layer}.bias"])
    want = tensors["policy.output.weight"] @ h + tensors["policy.output.bias"]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"format": "coexist.network/1", "input_shape": [10],
          "networks": {"policy": {"architecture": "conv_mlp", "hidden": [4], "output": 2}}},
         "conv_mlp needs a (channels, height, width)"),
        ({"format": "coexist.network/1", "input_shape": [10],
          "networks": {"policy": {"architecture": "transformer", "hidden": [4], "output": 2}}},
         "architecture must be one of"),
        ({"format": "coexist.network/1", "input_shape": [10],
          "networks": {"critic": {"architecture": "mlp", "hidden": [4], "output": 2}}},
         "unknown network 'critic'"),
        ({"format": "coexist.network/1", "input_shape": [10], "activation": "gelu",
          "networks": {"policy": {"architecture": "mlp", "hidden": [4], "output": 2}}},
         "activation must be one of"),
        ({"format": "coexist.network/1", "input_shape": [10],
          "networks": {"policy": {"architecture": "mlp", "hidden": [0], "output": 2}}},
         "must be a positive integer"),
        ([1, 2], "must be a JSON object"),
    ],
)
def test_bad_specs_are_refused(spec: object, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_spec(spec)
