"""The handover check builds state pairs that differ only in where the helped ingredient lies."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.critic_check import handover_pairs, handover_values
from policy_store.networks import init_tensors, parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from trainer.architecture import paper_spec


def test_pairs_differ_only_by_the_helped_ingredient_moving_to_the_shared_column() -> None:
    pairs = handover_pairs("bread_carrot", range(20))
    assert len(pairs) >= 15  # nearly every reset hides one of the two ingredients on the left
    for before, after in pairs:
        diff = np.argwhere(before != after)
        assert len(diff) == 2 and diff[0][0] == diff[1][0]  # one layer, two cells
        layer = diff[0][0]
        (x_from, _), (x_to, _) = sorted(((int(x), int(before[layer, x, y] - after[layer, x, y]))
                                         for _, x, y in diff), key=lambda t: -t[1])
        assert x_from < 3 and x_to == 3  # out of a left-only counter, onto the shared column


def test_values_are_the_critics_on_those_pairs() -> None:
    spec = parse_spec(paper_spec("task", (27, 9, 7), action_count=5, conv=True))
    critic = FastNetwork(spec, init_tensors(spec, 3))
    out = handover_values(critic, "bread_carrot", range(10))
    pairs = handover_pairs("bread_carrot", range(10))
    gaps = [critic.value(a) - critic.value(b) for b, a in pairs]
    assert out["layouts"] == len(pairs)
    assert out["mean_impact_of_handover"] == pytest.approx(float(np.mean(gaps)), abs=1e-9)
    assert out["share_valued_higher_after"] == pytest.approx(float(np.mean(np.array(gaps) > 0)))
