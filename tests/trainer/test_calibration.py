"""Critic calibration: the partner's value network fitted on its own policy's interaction episodes,
its policy untouched; plans switch it on per [interaction] section."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from policy_store.networks import init_tensors, parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from policy_store.store import PolicyStore
from trainer import envs
from trainer.architecture import paper_spec
from trainer.calibration import CalibrationConfig, calibrate_critic, fit_value, record_partner_returns
from trainer.executors import InlineExecutor
from trainer.plan import PlanError, load_plan, parse_plan
from trainer.runner import run_plan

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "trainer" / "plans" / "tiny.toml"
COOKING = parse_spec(paper_spec("task", (27, 9, 7), action_count=5, conv=True))


def test_episodes_are_seeded_and_nobody_delivers_with_a_random_partner() -> None:
    env = envs.make("cooking", n_agents=2, scenario="interaction")
    policy = FastNetwork(COOKING, init_tensors(COOKING, 4))
    views, returns, completion = record_partner_returns(env, "agent_1", "bread_carrot", policy,
                                                        {"still": 1, "random": 2}, seed=0)
    assert views.shape == (3 * 400, 27, 9, 7) and len(returns) == 3 * 400  # never delivered
    assert completion == {"still": 0.0, "random": 0.0}
    # The last step of an episode returns its own reward: the time penalty, 5 / 400.
    assert returns[399] == pytest.approx(-5 / 400, abs=1e-6)
    again = record_partner_returns(env, "agent_1", "bread_carrot", policy, {"still": 1, "random": 2},
                                   seed=0)
    assert np.array_equal(again[1], returns) and np.array_equal(again[0], views)
    other = record_partner_returns(env, "agent_1", "bread_carrot", policy, {"random": 1}, seed=1)
    assert not np.array_equal(other[0][:400], views[400:800])
    with pytest.raises(ValueError, match="unknown helper kind"):
        record_partner_returns(env, "agent_1", "bread_carrot", policy, {"greedy": 1}, seed=0)


def test_a_still_helper_leaves_the_left_agent_where_it_started() -> None:
    env = envs.make("cooking", n_agents=2, scenario="interaction")
    policy = FastNetwork(COOKING, init_tensors(COOKING, 4))
    views, _, _ = record_partner_returns(env, "agent_1", "bread_carrot", policy, {"still": 1}, seed=3)
    others = views[:, envs.cooking.L_OTHERS]  # agent_1's view of the other agent
    assert all(np.array_equal(others[0], o) for o in others)


def test_the_fit_lowers_the_error_and_leaves_the_policy_and_its_input() -> None:
    tensors = init_tensors(COOKING, 4)
    policy = FastNetwork(COOKING, tensors)
    env = envs.make("cooking", n_agents=2, scenario="interaction")
    views, returns, _ = record_partner_returns(env, "agent_1", "bread_carrot", policy, {"random": 3},
                                               seed=0)
    fitted, losses = fit_value(COOKING, tensors, views, returns, epochs=3)
    assert losses[-1] < losses[0]
    before = np.mean((np.array([policy.value(v) for v in views[::40]]) - returns[::40]) ** 2)
    after = np.mean((np.array([fitted.value(v) for v in views[::40]]) - returns[::40]) ** 2)
    assert after < 0.8 * before, (before, after)
    assert np.array_equal(fitted.logits(views[0]), policy.logits(views[0]))
    assert all(np.array_equal(tensors[k], init_tensors(COOKING, 4)[k]) for k in tensors)


def test_calibrate_critic_reports_what_it_did() -> None:
    spec = parse_spec(paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16)))
    tensors = init_tensors(spec, 1)
    config = CalibrationConfig(still_episodes=2, random_episodes=3, epochs=5, learning_rate=1e-2)
    fitted, done = calibrate_critic("particle", "a0", spec, tensors, {"max_steps": 25}, config, seed=2)
    assert done["samples"] == 5 * 25  # a random policy does not reach its area in 25 steps here
    assert set(done["partner_completion"]) == {"still", "random"}
    assert done["mse_after"] < done["mse_before"]
    assert len(done["epoch_mse"]) == 5 and done["config"]["epochs"] == 5
    view = np.zeros((4, 10, 10), dtype=np.float32)
    original = FastNetwork(spec, tensors)
    assert np.array_equal(fitted.logits(view), original.logits(view))
    assert fitted.value(view) != original.value(view)


@pytest.mark.parametrize(("values", "message"), [
    ({"still_episodes": -1}, "still_episodes must be a non-negative integer"),
    ({"still_episodes": 0, "random_episodes": 0}, "at least one episode"),
    ({"epochs": 0}, "epochs must be a positive integer"),
    ({"learning_rate": 0.0}, "learning_rate must be positive"),
    ({"episodes": 3}, "unknown critic_calibration setting"),
])
def test_bad_settings_are_refused_by_name(values: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CalibrationConfig.from_dict(values)
    raw = tomllib.loads(TINY.read_text())
    raw["interaction"]["critic_calibration"] = values
    with pytest.raises(PlanError, match=r"\[interaction\]\.critic_calibration: .*" + message):
        parse_plan(raw)


def test_a_calibrating_plan_changes_only_its_interaction_fingerprints_and_records_the_fit(
        tmp_path: Path) -> None:
    raw = tomllib.loads(TINY.read_text())
    raw["interaction"]["critic_calibration"] = {"still_episodes": 2, "random_episodes": 2}
    plan, base = parse_plan(raw), load_plan(TINY)
    moved = {j.id for j, k in zip(base.jobs, plan.jobs, strict=True) if j.fingerprint != k.fingerprint}
    assert moved == {"interaction/a0/seed0"}
    assert base.job("interaction/a0/seed0").critic_calibration is None
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    report = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                      executor=InlineExecutor(), out_dir=tmp_path / "run",
                      only=["task/a0/*", "interaction/*"])
    assert report.ok, report.failed
    store = PolicyStore.open(url, str(tmp_path / "artifacts"))
    try:
        version = store.get_version(report.trained["interaction/a0/seed0"])
        partner = report.trained["task/a0/seed0"]
    finally:
        store.close()
    done = version.metadata["critic_calibration"]
    assert done["samples"] == 4 * 10  # tiny.toml's episodes are 10 steps long
    assert done["mse_after"] <= done["mse_before"]
    assert [str(r) for r in version.trained_against] == [partner]
