"""The cooking-help experiment over training seeds: the paper's protocol, tests over seed means."""

from __future__ import annotations

from pathlib import Path

import pytest

from experiments.cooking_help import main, run_training_seeds
from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo

ZOO = Path(__file__).resolve().parents[2] / "zoo"


def _store_with_a_second_seed(tmp_path: Path) -> PolicyStore:
    """The zoo's cooking policies (training seed 0), and the same weights registered again as
    training seed 1 of the cooking plan: two seeds the protocol can pair."""
    store = PolicyStore.open(f"sqlite:///{tmp_path}/s.sqlite", str(tmp_path / "artifacts"),
                             check_schema=False)
    store.upgrade()
    import_zoo(store, ZOO, actor="test")
    for policy in store.list_policies(env="cooking"):
        if policy.kind.value not in ("task", "interaction", "goal_inference"):
            continue
        v = store.resolve(policy.name, "production")
        meta = dict(v.metadata) | {"seed": 1}
        store.register("cooking", policy.kind.value, policy.goal or "", store.artifacts.get(v.digest),
                       v.spec, actor="test", metadata=meta)
    return store


def test_training_seeds_are_played_with_the_next_seeds_partners_and_tested_over_seed_means(
        tmp_path: Path) -> None:
    store = _store_with_a_second_seed(tmp_path)
    try:
        figures = run_training_seeds(store, 1, [0, 1])
        with pytest.raises(ValueError, match=r"seed\(s\) \[2\]"):
            run_training_seeds(store, 1, [0, 2])
    finally:
        store.close()
    assert figures["training_seeds"] == [0, 1] and figures["tests_over"] == "per-training-seed means"
    # 2 training seeds × 3 goal combinations × 3 methods, one setup each, per variant
    assert figures["episodes"] == {"leaves": 18, "stays": 18}
    for key, metrics in figures["metrics"].items():
        assert metrics["others_completed"]["n"] == 2, key  # one mean per training seed
        assert 0.0 <= metrics["others_completed"]["mean"] <= 1.0
    assert figures["metrics"]["leaves/task"]["mean_task_weight"]["mean"] == 1.0
    # equal weighting gives the task policy ½ beside one other, 1 once the other has left
    assert 0.5 <= figures["metrics"]["leaves/equal"]["mean_task_weight"]["mean"] < 1.0
    assert 0.0 < figures["mean_task_weight"]["leaves"] < 1.0
    assert "stays: entropy − equal, others_completed" in figures["tests"]


def test_the_command_refuses_one_training_seed(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--training-seeds", "0", "--database-url", "sqlite://"])
    assert exit_.value.code == 2
    assert "two or more seeds" in capsys.readouterr().err
