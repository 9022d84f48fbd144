"""Shared by the store tests (and later ones): a toy environment and random-weight policies."""

from __future__ import annotations

from typing import Any

from policy_store.artifacts import encode_safetensors
from policy_store.networks import init_tensors, parse_spec
from trainer.architecture import paper_spec

TOY_ENV: dict[str, Any] = {
    "name": "toy",
    "observation_shapes": {"task": [2, 3, 3], "interaction": [2, 3, 3],
                           "goal_inference": [3, 2, 3, 3]},
    "action_count": 5,
    "goals": ["red", "green", "blue"],
    "options": {"size": 3},
}



def toy_spec(kind: str = "task") -> dict[str, Any]:
    """The paper's network for the toy environment's view of ``kind``."""
    view = {"task": "task", "joint": "task", "interaction": "interaction",
            "goal_inference": "goal_inference"}[kind]
    return paper_spec(kind, TOY_ENV["observation_shapes"][view], action_count=5,
                      goal_count=3, hidden=(8, 8), conv_channels=4)


def toy_weights(kind: str = "task", seed: int = 0) -> bytes:
    """Random weights matching ``toy_spec(kind)``."""
    return encode_safetensors(init_tensors(parse_spec(toy_spec(kind)), seed))
