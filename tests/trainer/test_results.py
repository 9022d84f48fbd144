"""`coexist results`: the paper's protocol over training seeds, figures files, and verdicts by test."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from helpers import particle_seed_store
from typer.testing import CliRunner

from service.cli import app
from trainer import results as paper
from trainer import stats
from trainer import verdicts as report
from trainer.evaluate import (
    Scenario,
    _World,
    alias_training_seeds,
    evaluate_training_seeds,
)

COMBOS = paper.SCENARIOS["particle-2"].combinations


def test_each_seed_plays_beside_the_next_seeds_task_policies(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (3, 5, 8), COMBOS)
    assert alias_training_seeds(store, "particle") == [3, 5, 8]
    loaded: list[str] = []
    real_load = store.load

    def spy(ref: Any) -> Any:
        loaded.append(str(ref))
        return real_load(ref)

    store.load = spy  # type: ignore[method-assign]
    scenario = Scenario("particle", 2, COMBOS[:2])
    results = evaluate_training_seeds(store, scenario, [3, 5, 8], methods=["task", "joint"], setups=2)
    assert len(results) == 3 * 2 * 2 * 2  # seeds × methods × combinations × setups
    assert {(r.seed, r.partner_seed) for r in results} == {(3, 5), (5, 8), (8, 3)}
    others = sorted({ref for ref in loaded if "/task/" in ref and ":seed-" in ref})  # not the engine's
    # Training seed 3's partners (e4, b1 are the others' goals) come from seed 5, and so on round.
    assert others == sorted(f"particle/task/{g}:seed-{s}" for g in ("b1", "e4") for s in (5, 8, 3))
    joints = sorted({ref for ref in loaded if "/joint/" in ref})
    assert joints == sorted(f"particle/joint/{'+'.join(c)}:seed-{s}" for c in COMBOS[:2] for s in (3, 5, 8))
    for seed in (3, 5, 8):  # each alias is that seed's version
        assert store.resolve("particle/task/b1", f"seed-{seed}").metadata["seed"] == seed
    with pytest.raises(ValueError, match="two training seeds"):
        evaluate_training_seeds(store, scenario, [3], methods=["task"], setups=1)
    store.close()


def test_seed_aliases_follow_each_plans_newest_version_and_skip_deprecated(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (0, 1), COMBOS[:1])
    from helpers import register_random_particle

    # A newer seed-1 version from the same plan, and one from another plan: the first wins.
    register_random_particle(store, "task", "a0", 77, {"seed": 1, "plan": {"name": "particle"}})
    newest = store.list_versions(env="particle", kind="task", goal="a0").items[-1]
    register_random_particle(store, "task", "a0", 78, {"seed": 1, "plan": {"name": "particle-zoo"}})
    register_random_particle(store, "task", "a0", 79, {"seed": 0, "plan": {"name": "particle"}})
    deprecated = store.list_versions(env="particle", kind="task", goal="a0").items[-1]
    store.deprecate(deprecated.ref, actor="t", reason="broken")
    assert alias_training_seeds(store, "particle", plan="particle") == [0, 1]
    assert store.resolve("particle/task/a0", "seed-1").number == newest.number
    seed0 = store.resolve("particle/task/a0", "seed-0")
    assert seed0.metadata["seed"] == 0 and seed0.number != deprecated.number
    assert alias_training_seeds(store, "particle", plan="nothing") == []
    store.close()


def test_goal_inference_is_binned_by_each_episodes_own_length() -> None:
    world = _World.__new__(_World)
    world._gi = [(0, 1.0, 1), (4, 0.0, 1), (9, 1.0, 1)]
    world.t = 10  # a 10-step episode: step t is in bin t
    hits, counts = world.gi_bins()
    assert counts == [1, 0, 0, 0, 1, 0, 0, 0, 0, 1] and hits[9] == 1.0 and hits[4] == 0.0
    world.t = 50  # the same steps in a 50-step episode all fall in its first tenth
    hits, counts = world.gi_bins()
    assert counts[0] == 2 and counts[1] == 1 and sum(counts) == 3


def _figures(methods: dict[str, dict[str, list[float]]], seeds: int = 5, **extra: Any) -> dict[str, Any]:
    return {"format": paper.FORMAT, "training_seeds": list(range(seeds)), "episodes": 30 * seeds,
            "methods": {m: {"episodes": 30 * seeds, "per_seed": v} for m, v in methods.items()}, **extra}


def test_verdicts_come_from_the_tests_over_training_seeds() -> None:
    claim = next(c for c in paper.CLAIMS if c.figure == "8" and c.scenario == "cooking-2"
                 and c.a == "entropy" and c.b == "joint")
    ahead = _figures({"entropy": {"team_reward": [40.0, 41.0, 39.5, 40.5, 40.2]},
                      "joint": {"team_reward": [17.0, 18.0, 16.0, 17.5, 19.0]}})
    v = report.judge(claim, ahead)
    assert v.verdict == stats.REPRODUCED and v.test is not None and v.test["p"] < 1e-4
    assert v.a is not None and v.a["n"] == 5 and v.seeds == 5
    behind = _figures({"entropy": {"team_reward": [17.0, 18.0, 16.0, 17.5, 19.0]},
                       "joint": {"team_reward": [40.0, 41.0, 39.5, 40.5, 40.2]}})
    assert report.judge(claim, behind).verdict == stats.REVERSED
    noise = _figures({"entropy": {"team_reward": [10.0, 30.0, 20.0, 25.0, 15.0]},
                      "joint": {"team_reward": [18.0, 22.0, 19.0, 21.0, 20.0]}})
    assert report.judge(claim, noise).verdict == stats.NOT_REPRODUCED
    assert report.judge(claim, None).verdict == stats.NOT_MEASURED
    missing = _figures({"entropy": {"team_reward": [1.0] * 5}},
                       missing_methods={"joint": "cooking/joint/x has no version of training seed 2"})
    v = report.judge(claim, missing)
    assert v.verdict == stats.NOT_MEASURED and "training seed 2" in v.why
    # Equivalence within 5 points of completion: a 1-point gap with little noise holds, 20 points not.
    tie = next(c for c in paper.CLAIMS if c.metric == "focal_completed" and c.expected == "equal"
               and c.scenario == "particle-2")
    near = _figures({"entropy": {"focal_completed": [0.90, 0.91, 0.89, 0.90, 0.92]},
                     "task": {"focal_completed": [0.91, 0.92, 0.90, 0.91, 0.91]}})
    assert report.judge(tie, near).verdict == stats.REPRODUCED
    far = _figures({"entropy": {"focal_completed": [0.70, 0.71, 0.69, 0.70, 0.72]},
                    "task": {"focal_completed": [0.91, 0.92, 0.90, 0.91, 0.91]}})
    assert report.judge(tie, far).verdict == stats.NOT_REPRODUCED
    # A tie within 1% of a zero mean has no margin to test.
    relative = next(c for c in paper.CLAIMS if c.relative and c.scenario == "particle-2")
    zero = _figures({relative.a: {"team_reward": [0.1, -0.1, 0.0]}, relative.b: {"team_reward": [0.0] * 3}})
    v = report.judge(relative, zero)
    assert v.verdict == stats.NOT_MEASURED and "mean is 0" in v.why


def test_measure_writes_figures_and_render_tests_every_claim(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (0, 1, 2), COMBOS, without_joint={2: "d3+a4"})
    figures = tmp_path / "docs" / "figures" / "paper"
    written = paper.measure(store, ["training-particle", "particle-2", "cooking-2"], figures,
                            plan="particle", episodes_per_seed=3)
    store.close()
    assert list(written) == ["training-particle", "particle-2"]  # the store has no cooking
    data = json.loads(written["particle-2"].read_text())
    assert data["training_seeds"] == [0, 1, 2] and data["episodes_per_seed_per_combination"] == 1
    assert set(data["methods"]) == {"entropy", "equal", "task", "perfect_gi"}
    assert "training seed 2" in data["missing_methods"]["joint"]  # one seed lacks a joint learner
    assert data["episodes"] == 4 * 3 * 3 and data["methods"]["task"]["episodes"] == 9
    assert all(len(v) == 3 for v in data["methods"]["entropy"]["per_seed"].values())
    # CPU time from each version's wall time; a seed batch's (the task policies', 2 seeds a
    # process) is shared: 3 seeds × (6 tasks × 18 s + 6 helpers × 36 s + GI 36 s) + 8 joints × 36 s.
    cost = json.loads(written["training-particle"].read_text())["training"]
    assert cost["cpu_hours"] == pytest.approx((3 * (6 * 18 + 6 * 36 + 36) + 8 * 36) / 3600, abs=1e-3)
    assert cost["cpu_hours_by_kind"]["task"] == pytest.approx(3 * 6 * 18 / 3600, abs=1e-3)
    # The scenario counts only what its methods played: the 6 task policies, the interaction
    # policies of the others' 3 goals and GI, not the other helpers nor the joint learners (joint
    # is not played: seed 2 lacks one).
    played = data["training"]
    assert played["cpu_hours"] == pytest.approx(3 * (6 * 18 + 3 * 36 + 36) / 3600, abs=1e-3)
    assert set(played["cpu_hours_by_kind"]) == {"task", "interaction", "goal_inference"}
    assert played["cpu_hours_by_kind"]["task"] == cost["cpu_hours_by_kind"]["task"]
    hits = data["methods"]["entropy"]["gi_counts_per_seed"]
    assert [sum(h) for h in hits] == [3 * 50] * 3  # one guess a step, 50 steps, 3 episodes a seed

    out = tmp_path / "docs" / "results.md"
    verdicts = report.render(figures, out)
    assert len(verdicts) == len(paper.CLAIMS)
    text = out.read_text()
    by_scenario = {v.claim.scenario for v in verdicts if v.verdict != stats.NOT_MEASURED}
    assert by_scenario == {"particle-2", "training-particle"}
    joint = [v for v in verdicts if v.claim.scenario == "particle-2" and "joint" in (v.claim.a, v.claim.b)]
    assert joint and all(v.verdict == stats.NOT_MEASURED and "training seed 2" in v.why for v in joint)
    measured = [v for v in verdicts if v.verdict != stats.NOT_MEASURED]
    assert all(v.test is not None and not math.isnan(v.test["p"]) for v in measured)
    assert "| 11 | particle-2 | entropy weighting beats equal weighting" in text
    assert "figures/paper/" in text and "](results/fig-7.png)" in text
    assert (tmp_path / "docs" / "results" / "fig-9.png").stat().st_size > 1000
    assert json.loads((figures / "verdicts.json").read_text())[0]["claim"]["figure"] == "5"


def test_the_command_measures_a_figure_and_refuses_bad_input(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (0, 1), COMBOS)
    url, root = f"sqlite:///{tmp_path / 'seeds.sqlite'}", str(tmp_path / "art")
    store.close()
    runner = CliRunner()
    figures, out = tmp_path / "fig", tmp_path / "docs" / "results.md"
    common = ["--figures-dir", str(figures), "--out", str(out)]
    bad = runner.invoke(app, ["results", "--figure", "6", *common])
    assert bad.exit_code == 1 and "unknown figure '6'" in bad.output
    one = runner.invoke(app, ["results", "--figure", "7", "--seeds", "0", "--database-url", url,
                              "--artifact-root", root, *common])
    assert one.exit_code == 1 and "two or more training seeds" in one.output
    ok = runner.invoke(app, ["results", "--figure", "11", "--episodes-per-seed", "3",
                             "--database-url", url, "--artifact-root", root, *common])
    assert ok.exit_code == 0, ok.output
    assert (figures / "particle-2.json").exists() and "measured claims reproduced" in ok.output
    again = runner.invoke(app, ["results", *common])  # render only, from the files
    assert again.exit_code == 0 and out.read_text().startswith("# Results")
    for argv, why in ((["--scenario", "particle-3"], "unknown scenario 'particle-3'"),
                      (["--figure", "8", "--scenario", "particle-5"],
                       "not among the scenarios of --figure 8")):
        refused = runner.invoke(app, ["results", *argv, "--database-url", url, "--artifact-root", root,
                                      *common])
        assert refused.exit_code == 1 and why in refused.output
    (figures / "particle-2.json").unlink()
    only = runner.invoke(app, ["results", "--scenario", "particle-2", "--episodes-per-seed", "3",
                               "--database-url", url, "--artifact-root", root, *common])
    assert only.exit_code == 0, only.output
    # particle-2 alone: Fig. 11 and the bare --scenario play nothing else.
    assert (figures / "particle-2.json").exists() and not (figures / "particle-5.json").exists()


def test_every_claim_names_a_known_scenario_and_methods() -> None:
    for c in paper.CLAIMS:
        if c.figure == "5":
            assert c.scenario in paper.TRAINING and c.metric in ("task_return", "interaction_return")
            continue
        spec = paper.SCENARIOS[c.scenario]
        if c.metric != "gi":
            assert {c.a, c.b} <= set(spec.methods), c
        assert c.expected in ("greater", "less", "equal") and (c.expected != "equal" or c.margin)
    assert set(paper.FIGURES) == {"5", "7", "8", "9", "10", "11"}
    assert paper.figure_scenarios("all") == (*paper.TRAINING, *paper.SCENARIOS)


def test_fig5_tests_the_training_curves_of_every_seed(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (0, 1, 2), COMBOS[:1])
    figures = tmp_path / "fig"
    written = paper.measure(store, paper.figure_scenarios("5"), figures)
    store.close()
    assert list(written) == ["training-particle"]
    data = json.loads(written["training-particle"].read_text())
    task = data["kinds"]["task"]
    assert task["goals"] == 2 and task["seeds"] == 3 and len(task["curve_per_seed"][0]) == 20
    # seed 1: episodes 0-1 average 0.01 + 0.05, episodes 18-19 average 0.01 + 1.85
    assert task["first_tenth"][1] == pytest.approx(0.06) and task["last_tenth"][1] == pytest.approx(1.86)
    verdicts = {v.claim.metric: v for v in report.render(figures, tmp_path / "docs" / "results.md")
                if v.claim.scenario == "training-particle"}
    assert verdicts["task_return"].verdict == stats.REPRODUCED
    assert verdicts["interaction_return"].verdict == stats.NOT_REPRODUCED
    assert (tmp_path / "docs" / "results" / "fig-5.png").exists()


def test_independent_partners_replace_the_next_seeds_where_a_scenario_asks(tmp_path: Path) -> None:
    from trainer.independent import train_partners

    store = particle_seed_store(tmp_path, (0, 1), COMBOS)
    figures = tmp_path / "fig"
    assert paper.measure(store, ["particle-2-sb3"], figures, episodes_per_seed=3) == {}  # no partners yet
    methods, missing = paper.available_methods(store, paper.SCENARIOS["particle-2-sb3"], [0, 1])
    assert methods == [] and "aliased 'sb3'" in missing["entropy"]
    sb3 = train_partners(store, "particle", ["e4", "b1", "a4"], episodes=2, seed=0)
    loaded: list[str] = []
    real_load = store.load
    store.load = lambda ref: (loaded.append(str(ref)), real_load(ref))[1]  # type: ignore[method-assign]
    written = paper.measure(store, ["particle-2-sb3"], figures, episodes_per_seed=3)
    data = json.loads(written["particle-2-sb3"].read_text())
    assert data["partners"] == "the task policies aliased 'sb3'" and data["training_seeds"] == [0, 1]
    assert sorted({r for r in loaded if "/task/" in r and ":" in r}) == sorted(
        f"particle/task/{g}:sb3" for g in ("e4", "b1", "a4"))
    assert len(sb3) == 3
    # The partners' training counts as its own kind, from their own metadata.
    partner_s = sum(store.get_version(ref).metadata["summary"]["wall_time_s"] for ref in sb3)
    assert data["training"]["cpu_hours_by_kind"]["partners"] == pytest.approx(partner_s / 3600, abs=1e-3)
    store.close()
