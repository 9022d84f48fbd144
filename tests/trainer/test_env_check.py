"""`coexist env check` and the plugin registry: the built-ins pass, a plugin that keeps the
contract passes, and each kind of breakage fails the check that names it."""

from __future__ import annotations

import json
import os
from importlib import metadata
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app
from trainer import envs
from trainer.env_check import check

PLUGINS = "tests.trainer.plugin_envs"


def _failed(name: str) -> dict[str, str]:
    return {f.check: f.detail for f in check(f"{PLUGINS}:{name}") if not f.ok}


def test_a_plugin_that_keeps_the_contract_passes_every_check() -> None:
    findings = check(f"{PLUGINS}:good")
    assert [f.check for f in findings if not f.ok] == []
    assert len(findings) == 13


@pytest.mark.parametrize("env", ["cooking", "foraging", "particle"])
def test_the_built_ins_pass(env: str) -> None:
    assert [f for f in check(env) if not f.ok] == []


@pytest.mark.parametrize(("factory", "check_name", "says"), [
    ("raises", "factory", "RuntimeError: the simulator could not start"),
    ("no_gi_view", "coexist methods", "missing goal_inference_observation"),
    ("wrong_shape", "views: shapes, dtype, finite", "shape (16,), expected (17,)"),
    ("float64", "views: shapes, dtype, finite", "dtype float64, expected float32"),
    ("newest_first", "goal-inference history, oldest first", "is newest first"),
    ("unseeded", "views: deterministic under a seed", "differs at step 0"),
    ("wrong_action_count", "spec", "action_count is 4, but action_space('agent_0') has 3"),
    ("blind_interaction", "interaction view pairs the agents", "the same for every other agent"),
    ("stray_goal", "goals_for", "['upstairs'], which are not goals of the spec"),
    ("accepts_unknown_goal", "reset with goals", "an unknown goal must raise"),
    ("bad_goal_name", "spec as the store records it", "the store refuses spec(): invalid goal 'Left'"),
    ("odd_agent_names", "agent counts", "possible_agents must be agent_0"),
    ("goal_not_in_infos", "reset with goals", "each agent's info must name its goal"),
])
def test_each_breakage_fails_the_check_that_names_it(factory: str, check_name: str, says: str) -> None:
    failed = _failed(factory)
    assert check_name in failed, failed
    assert says in failed[check_name], failed[check_name]


def test_the_cli_exits_1_with_the_failures_and_0_with_a_summary() -> None:
    runner = CliRunner()
    bad = runner.invoke(app, ["env", "check", f"{PLUGINS}:newest_first"])
    assert bad.exit_code == 1
    assert "FAIL goal-inference history, oldest first" in bad.output and "1 of 13 checks failed" in bad.output
    good = runner.invoke(app, ["env", "check", f"{PLUGINS}:good", "-o", "n_agents=3"])
    assert good.exit_code == 0, good.output
    assert "corridor" in good.output and "all 13 checks passed" in good.output
    unknown = runner.invoke(app, ["env", "check", "no_such_env"])
    assert unknown.exit_code == 2 and "unknown environment 'no_such_env'" in unknown.output


def test_module_factory_names_resolve_to_the_spec_name_and_carry_to_children(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(envs.CARRIED, "")  # restored after the test, whatever resolve() sets
    assert envs.resolve(f"{PLUGINS}:good") == "corridor"
    assert envs.make("corridor").spec().name == "corridor"  # now known by its name, here …
    assert os.environ[envs.CARRIED] == f"corridor={PLUGINS}:good"  # … and in processes started now
    with pytest.raises(envs.UnknownEnvironmentError, match=r"no module 'tests\.trainer\.nowhere'"):
        envs.make("tests.trainer.nowhere:env")
    with pytest.raises(envs.UnknownEnvironmentError, match="has no 'missing'"):
        envs.make(f"{PLUGINS}:missing")


class _EntryPoint:
    def __init__(self, name: str, value: str, dist: str) -> None:
        self.name, self.value, self.dist = name, value, type("D", (), {"name": dist})()


def test_the_built_ins_come_from_entry_points_and_a_name_two_plugins_claim_is_an_error(
        monkeypatch: pytest.MonkeyPatch) -> None:
    mine = {ep.name: ep.value for ep in metadata.entry_points(group=envs.ENTRY_POINT_GROUP)}
    assert mine["cooking"] == "trainer.envs.cooking:env" and mine["foraging"] == "trainer.envs.foraging:env"
    monkeypatch.setenv(envs.CARRIED, "")
    fake = [_EntryPoint("corridor", f"{PLUGINS}:good", "corridor-a"),
            _EntryPoint("corridor", f"{PLUGINS}:float64", "corridor-b"),
            _EntryPoint("particle", "trainer.envs.particle:env", "coexist-policies")]
    monkeypatch.setattr(envs.metadata, "entry_points", lambda group: fake)
    envs.refresh()
    try:
        assert envs.names() == ("corridor", "particle")
        with pytest.raises(envs.UnknownEnvironmentError) as err:
            envs.make("corridor")
        assert "corridor-a" in str(err.value) and "corridor-b" in str(err.value)
        assert envs.make("particle").spec().name == "particle"
    finally:
        monkeypatch.undo()
        envs.refresh()
    assert "cooking" in envs.names()


def test_registration_refuses_an_env_whose_views_do_not_match_its_spec(tmp_path: Path) -> None:
    runner = CliRunner()
    store = ["--database-url", f"sqlite:///{tmp_path}/s.sqlite", "--artifact-root", str(tmp_path / "a")]
    assert runner.invoke(app, ["store", "upgrade", *store[:2]]).exit_code == 0
    bad = runner.invoke(app, ["store", "envs", "register", f"{PLUGINS}:wrong_shape", *store])
    assert bad.exit_code == 1 and "task_observation('agent_0'): shape (16,), expected (17,)" in bad.output
    assert "run `coexist env check" in bad.output
    listed = runner.invoke(app, ["store", "envs", *store, "--json"])
    assert json.loads(listed.output) == []  # nothing recorded
    for broken, says in (("raises", "factory raised RuntimeError: the simulator could not start"),
                         ("no_gi_view", "its views could not be read (TypeError")):
        refused = runner.invoke(app, ["store", "envs", "register", f"{PLUGINS}:{broken}", *store])
        assert refused.exit_code == 1 and says in refused.output, refused.output
    ok = runner.invoke(app, ["store", "envs", "register", f"{PLUGINS}:good", *store])
    assert ok.exit_code == 0 and "registered environment corridor (3 goals)" in ok.output
