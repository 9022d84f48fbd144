"""Batch evaluation: lockstep episodes, the methods, metrics with confidence intervals, reports —
the same numbers in process and over REST."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from policy_store.store import PolicyStore
from service.cli import app
from service.process import free_port, spawn_serve, stop, wait_ready
from tests.trainer.helpers import register_random_particle
from trainer.evaluate import (
    METHODS,
    Scenario,
    evaluate,
    mean_ci,
    over_rest,
    summarize,
    trained_world,
    write_report,
)

GOALS = ("a0", "e4")


SCENARIO = Scenario("particle", 2, (("a0", "e4"),), {"max_steps": 12})


def test_every_method_runs_and_seeds_reproduce(particle_store: PolicyStore) -> None:
    results = evaluate(particle_store, SCENARIO, episodes=3, seeds=(0, 1))
    assert len(results) == len(METHODS) * 2 * 3
    assert {r.method for r in results} == set(METHODS)
    assert all(r.steps == 12 for r in results)
    again = evaluate(particle_store, SCENARIO, episodes=3, seeds=(0, 1))
    assert [r.focal_reward for r in again] == [r.focal_reward for r in results]
    by = {m: [r.focal_reward for r in results if r.method == m] for m in METHODS}
    assert by["entropy"] != by["task"]  # the blend changes what the focal agent does
    assert by["joint"] != by["task"]
    scores = [r for r in results if r.method == "entropy"]
    assert all(0.0 <= r.others_completed <= 1.0 for r in scores)
    assert all(sum(r.gi_counts) == 12 for r in scores)  # one other agent scored every step
    assert all(sum(r.gi_counts) == 0 for r in results if r.method == "perfect_gi")


def test_summary_is_per_seed_means_with_a_t_interval(particle_store: PolicyStore) -> None:
    results = evaluate(particle_store, SCENARIO, methods=("task",), episodes=4, seeds=(0, 1, 2))
    per_seed = [np.mean([r.focal_reward for r in results if r.seed == s]) for s in (0, 1, 2)]
    got = summarize(results)["task"]["focal_reward"]
    assert got["mean"] == pytest.approx(float(np.mean(per_seed)))
    t975 = 4.302653  # Student's t, 2 degrees of freedom, 97.5th percentile
    assert got["ci95"] == pytest.approx(t975 * float(np.std(per_seed, ddof=1)) / math.sqrt(3))
    stat = mean_ci([1.0, 2.0, 3.0])
    assert (stat["mean"], round(stat["ci95"], 3), stat["n"]) == (2.0, 2.484, 3)
    assert math.isnan(mean_ci([5.0])["ci95"])


def test_report_files(particle_store: PolicyStore, tmp_path: Path) -> None:
    results = evaluate(particle_store, SCENARIO, methods=("entropy", "task"), episodes=2, seeds=(0, 1))
    summary = write_report(tmp_path / "out", SCENARIO, results)
    assert set(summary) == {"entropy", "task"}
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["completion.png", "gi_accuracy.png", "report.md", "results.json", "reward.png"]
    table = [line for line in (tmp_path / "out" / "report.md").read_text().splitlines()
             if line.startswith("| entropy") or line.startswith("| task")]
    assert len(table) == 2 and "(2 seeds)" in table[0]
    assert (tmp_path / "out" / "completion.png").read_bytes()[:4] == b"\x89PNG"


def test_over_rest_equals_in_process(particle_store: PolicyStore, tmp_path: Path) -> None:
    port = free_port()
    proc = spawn_serve(port, env={"COEXIST_DATABASE_URL": particle_store.url,
                                  "COEXIST_ARTIFACT_ROOT": particle_store.artifacts.describe()})
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        local = evaluate(particle_store, SCENARIO, methods=("entropy",), episodes=2, seeds=(3,))
        remote = evaluate(particle_store, SCENARIO, methods=("entropy",), episodes=2, seeds=(3,),
                          step=over_rest(base))
    finally:
        stop(proc)
    assert [r.focal_reward for r in remote] == pytest.approx([r.focal_reward for r in local])
    assert [r.gi_hits for r in remote] == [r.gi_hits for r in local]


def test_cli(particle_store: PolicyStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COEXIST_DATABASE_URL", particle_store.url)
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", particle_store.artifacts.describe())
    runner = CliRunner()
    ok = runner.invoke(app, ["evaluate", "particle", "-c", "a0,e4", "--episodes", "2", "--seeds", "0,1",
                             "--methods", "entropy,task", "--out", str(tmp_path / "cli")])
    assert ok.exit_code == 0, ok.output
    assert "8 episodes" in ok.output and (tmp_path / "cli" / "report.md").exists()
    bad = runner.invoke(app, ["evaluate", "particle", "-c", "a0", "--agents", "2"])
    assert bad.exit_code == 2 and "names 1 goals for 2 agents" in bad.output
    unknown = runner.invoke(app, ["evaluate", "particle", "-c", "a0,e4", "--methods", "magic",
                                  "--out", str(tmp_path / "x")])
    assert unknown.exit_code == 1 and "unknown method" in unknown.output


def _retrain(store: PolicyStore, goal: str, seed: int, options: dict[str, object]) -> None:
    """A new production task policy for ``goal`` that says it was trained with ``options``."""
    register_random_particle(store, "task", goal, seed, metadata={"env_options": options})


def test_episodes_are_played_in_the_world_the_task_policies_were_trained_in(
        particle_store: PolicyStore) -> None:
    for goal in GOALS:
        _retrain(particle_store, goal, 50, {"n_agents": 1, "max_steps": 7})
    bare = Scenario("particle", 2, (("a0", "e4"),))
    world = trained_world(particle_store, bare)
    assert world.env_options == {"max_steps": 7}  # n_agents is the scenario's, not training's
    results = evaluate(particle_store, bare, methods=("task",), episodes=2, seeds=(0,))
    assert [r.steps for r in results] == [7, 7]
    told = evaluate(particle_store, SCENARIO, methods=("task",), episodes=2, seeds=(0,))
    assert [r.steps for r in told] == [12, 12]  # the scenario's own options win


def test_task_policies_from_different_worlds_must_be_settled(
        particle_store: PolicyStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _retrain(particle_store, "a0", 50, {"max_steps": 7})
    _retrain(particle_store, "e4", 51, {"max_steps": 9})
    with pytest.raises(ValueError, match=r"different 'max_steps' \(particle/task/a0@2: 7, "
                                         r"particle/task/e4@2: 9"):
        trained_world(particle_store, Scenario("particle", 2, (("a0", "e4"),)))
    monkeypatch.setenv("COEXIST_DATABASE_URL", particle_store.url)
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", particle_store.artifacts.describe())
    runner = CliRunner()
    args = ["evaluate", "particle", "-c", "a0,e4", "--episodes", "1", "--seeds", "0",
            "--methods", "task", "--out", str(tmp_path / "cli")]
    unsettled = runner.invoke(app, args)
    assert unsettled.exit_code == 2 and "set max_steps in the scenario" in unsettled.output
    settled = runner.invoke(app, [*args, "--env-option", "max_steps=5"])
    assert settled.exit_code == 0, settled.output
    payload = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert payload["scenario"]["env_options"] == {"max_steps": 5}
    assert [e["steps"] for e in payload["episodes"]] == [5]
    bad = runner.invoke(app, [*args, "--env-option", "max_steps"])
    assert bad.exit_code == 2 and "KEY=VALUE" in bad.output
