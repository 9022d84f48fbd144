"""Restarts: an attempt below the rule's completion rate is abandoned at the rule's episode and the
job starts over with the next seed; a kept first attempt equals the run without the rule."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from policy_store.store import PolicyStore
from tests.trainer.helpers import RULE, SMALL, SPEC, Coin
from trainer.executors import InlineExecutor
from trainer.plan import PlanError, load_plan, parse_plan
from trainer.ppo import train
from trainer.restarts import RestartRule, train_with_restarts
from trainer.runner import run_plan

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "trainer" / "plans" / "tiny.toml"


def test_rule_settings_are_checked_by_name() -> None:
    with pytest.raises(ValueError, match=r"restart\.by_episode must be a positive integer"):
        RestartRule(by_episode=0, min_completion=0.1)
    with pytest.raises(ValueError, match=r"restart.window \(600\) must not exceed"):
        RestartRule(by_episode=500, min_completion=0.1, window=600)
    with pytest.raises(ValueError, match=r"restart.min_completion must be a number in \(0, 1\]"):
        RestartRule(by_episode=500, min_completion=1.5)
    with pytest.raises(ValueError, match="unknown restart setting"):
        RestartRule.from_dict({"by_episode": 10, "min_completion": 0.1, "tries": 2})
    assert RULE.window_completion([True] * 99) is None  # not judged before by_episode
    assert RULE.window_completion([False] * 50 + [True] * 10 + [False] * 40 + [True] * 9) == 0.2


def test_a_failing_attempt_is_abandoned_at_the_rules_episode_and_the_next_seed_kept() -> None:
    result, attempts = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                           rule=RULE)
    assert [a["seed"] for a in attempts] == [0, 1000]
    assert [a["abandoned"] for a in attempts] == [True, False]
    first = attempts[0]
    # Stopped at the first update past episode 100 (64-step rollouts of one-step episodes).
    assert 100 <= first["episodes"] < 100 + 64 and first["window_completion"] == 0.0
    assert attempts[1]["episodes"] == 300 and attempts[1]["window_completion"] > 0.2
    assert not result.abandoned and len(result.episodes.returns) == 300


def test_the_last_attempt_runs_its_whole_budget_even_when_it_fails() -> None:
    result, attempts = train_with_restarts(Coin(unlucky={0, 1000, 2000}), SPEC, SMALL,
                                           episodes=200, seed=0, rule=RULE)
    assert [a["abandoned"] for a in attempts] == [True, True, False]
    assert [a["seed"] for a in attempts] == [0, 1000, 2000]
    assert len(result.episodes.returns) == 200 and result.summary()["final_completion_rate"] == 0.0


def test_a_kept_first_attempt_is_bit_identical_to_the_run_without_the_rule() -> None:
    kept, attempts = train_with_restarts(Coin(unlucky=set()), SPEC, SMALL, episodes=200, seed=4,
                                         rule=RULE)
    plain = train(Coin(unlucky=set()), SPEC, SMALL, episodes=200, seed=4)
    assert len(attempts) == 1 and not attempts[0]["abandoned"]
    assert kept.episodes.returns == plain.episodes.returns
    for name, tensor in plain.tensors().items():
        np.testing.assert_array_equal(kept.tensors()[name], tensor)


def _tiny_raw() -> dict[str, Any]:
    return tomllib.loads(TINY.read_text())


@pytest.mark.parametrize(("restart", "message"), [
    ({"by_episode": 5}, "restart: .*min_completion"),
    ({"by_episode": 5, "min_completion": 0.1, "window": 10}, "must not exceed"),
    ({"by_episode": 20, "min_completion": 0.1, "window": 5}, r"by_episode \(20\) must be below"),
    ({"by_episode": 5, "min_completion": 0.1, "windows": 2}, "unknown restart setting"),
])
def test_bad_restart_tables_are_refused(restart: dict[str, Any], message: str) -> None:
    raw = _tiny_raw()
    raw["task"]["restart"] = restart
    with pytest.raises(PlanError, match=message):
        parse_plan(raw)


def test_the_rule_leaves_fingerprints_alone_and_its_attempts_reach_the_metadata(tmp_path: Path) -> None:
    raw = _tiny_raw()
    # A 10-step particle episode never reaches its area this early: every attempt is below 100%.
    raw["task"]["restart"] = {"by_episode": 8, "min_completion": 1.0, "window": 4, "attempts": 2}
    with_rule, without = parse_plan(raw), load_plan(TINY)
    assert [j.fingerprint for j in with_rule.jobs] == [j.fingerprint for j in without.jobs]
    task = with_rule.job("task/a0/seed0")
    assert task.restart["attempts"] == 2 and not with_rule.job("joint/e4+a0/seed0").restart
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    report = run_plan(with_rule, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                      executor=InlineExecutor(), out_dir=tmp_path / "run", only=["task/a0/*"])
    assert report.ok, report.failed
    store = PolicyStore.open(url, str(tmp_path / "artifacts"))
    try:
        version = store.get_version(report.trained[task.id])
    finally:
        store.close()
    restart = version.metadata["restart"]
    assert restart["rule"]["by_episode"] == 8
    attempts = restart["attempts"]
    assert [a["seed"] for a in attempts] == [0, 1000]
    assert attempts[0]["abandoned"] and not attempts[1]["abandoned"]
    assert attempts[1]["episodes"] == 20
    cost = version.metadata["training_cost"]
    assert cost["attempts"] == 2
    assert cost["env_steps"] == attempts[0]["env_steps"] + attempts[1]["env_steps"]
    assert version.metadata["plan"]["fingerprint"] == task.fingerprint


def test_an_abandoned_attempt_is_reported_and_always_logged(capsys: pytest.CaptureFixture[str]) -> None:
    from trainer.cli import _event_log

    seen: list[dict[str, float]] = []
    train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=150, seed=0, rule=RULE,
                        progress=seen.append)
    ends = [s for s in seen if s.get("abandoned")]
    assert len(ends) == 1 and ends[0]["attempt"] == 1 and ends[0]["window_completion"] == 0.0
    assert {s["attempt"] for s in seen} == {1.0, 2.0}
    on_event, _ = _event_log(load_plan(TINY))
    on_event("task/a0/seed0", "progress", {"episodes": 5.0, "attempt": 1.0})  # logged: the first
    on_event("task/a0/seed0", "progress", {"episodes": 6.0, "attempt": 1.0})  # throttled
    on_event("task/a0/seed0", "progress", ends[0])  # logged although within the minute
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "(attempt 1)" in lines[0]
    assert "attempt 1 abandoned after" in lines[1] and "completion 0 in the restart rule's window" in lines[1]
