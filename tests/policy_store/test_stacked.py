"""One stacked forward equals G separate module calls, for MLPs and conv + MLP."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_store.networks import build_loaded_module, init_tensors, parse_spec
from policy_store.networks.stacked import StackedPolicies
from trainer.architecture import paper_spec


@pytest.mark.parametrize("shape", [[400], [4, 5, 6]])
def test_stacked_equals_the_loop(shape: list[int]) -> None:
    spec = parse_spec(paper_spec("interaction", shape, action_count=5))
    tensors = [init_tensors(spec, seed=g) for g in range(7)]
    for g, t in enumerate(tensors):  # distinct biases per policy, so a mix-up would show
        for k in t:
            if k.endswith("bias"):
                t[k] = np.full_like(t[k], 0.1 * g)
    stack = StackedPolicies(spec, tensors, "policy")
    x = torch.randn(3, *shape)
    got = stack.forward_shared(x)
    assert got.shape == (7, 3, 5)
    for g, t in enumerate(tensors):
        want = build_loaded_module(spec, t)(x)["policy"].detach()
        torch.testing.assert_close(got[g], want, rtol=1e-5, atol=1e-5)
