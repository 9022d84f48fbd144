"""`coexist results`: the paper's findings re-measured on a zoo, written to one Markdown file.

One command regenerates ``docs/results.md``: the zoo is imported into a temporary store, each
environment it holds is evaluated in the paper's scenarios (cooking with 2, 3 and 4 agents,
particle and foraging with 2 and 5) with every method whose policies exist, and each finding of
the paper is checked against the measured figures and reported as measured — reproduced or not.
Nothing here is tuned to the expected answer: the scenarios, seeds and episode counts are fixed
below and written into the report.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policy_store.entities import JOINT_GOAL_SEPARATOR
from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo
from trainer.evaluate import METHODS, Scenario, evaluate, trained_world, write_report

# Goal combinations per (environment, agents): agent_0 (the focal agent) first. Cooking's left room
# cooks the first three recipes, its right room the other four (docs/env-cooking.md).
COMBINATIONS: dict[tuple[str, int], tuple[tuple[str, ...], ...]] = {
    ("cooking", 2): (("tomato_lettuce", "bread_carrot"), ("cucumber_onion", "bread_banana"),
                     ("apple_watermelon", "bread_pepper")),
    ("cooking", 3): (("tomato_lettuce", "bread_carrot", "bread_banana"),
                     ("cucumber_onion", "bread_pepper", "bread_tomato")),
    ("cooking", 4): (("tomato_lettuce", "bread_carrot", "bread_banana", "bread_pepper"),),
    ("particle", 2): (("a0", "e4"), ("c2", "b1"), ("d3", "a4")),
    ("particle", 5): (("b1", "c3", "d0", "a4", "e2"),),
    ("foraging", 2): (("collect_food", "collect_food"),),
    ("foraging", 5): (("collect_food",) * 5,),
}


JOINT_CLAIM = "blending beats the joint learner (team reward)"


def _report_table(target: Path, base: Path) -> str:
    """The tables of ``target/report.md`` (its title lines dropped), links made relative to ``base``."""
    table = (target / "report.md").read_text().split("\n", 3)[3]
    return table.replace("](", f"]({target.relative_to(base)}/")


@dataclass(frozen=True)
class Finding:
    """One claim of the paper and what was measured."""

    claim: str
    scenario: str
    holds: bool | None
    figures: str
    verdict: str = ""
    """yes / no — within noise / no — the opposite / not measured."""


def _available(store: PolicyStore, env: str, combo: tuple[str, ...]) -> list[str]:
    """The methods whose policies the store holds for this combination."""
    names = {p.name for p in store.list_policies(env=env)}
    need_task = all(f"{env}/task/{g}" in names for g in combo)
    if not need_task:
        return []
    methods = ["task"]
    others_ok = any(f"{env}/interaction/{g}" in names for g in combo[1:])
    if others_ok and f"{env}/goal_inference" in names:
        methods += ["entropy", "equal"]
    if others_ok:
        methods.append("perfect_gi")
    if f"{env}/joint/{JOINT_GOAL_SEPARATOR.join(combo)}" in names:
        methods.append("joint")
    return [m for m in METHODS if m in methods]


def _stat(summary: dict[str, Any], method: str, metric: str) -> tuple[float, float]:
    s = summary.get(method, {}).get(metric)
    return (math.nan, math.nan) if s is None else (s["mean"], s["ci95"])


def _findings(env: str, agents: int, summary: dict[str, Any], goal_count: int) -> list[Finding]:
    name = f"{env}, {agents} agents"
    out = []

    def cmp(claim: str, a: str, b: str, metric: str) -> None:
        """``a`` beats ``b``: by more than the two intervals combined (about 95% confidence)."""
        (ma, ca), (mb, cb) = _stat(summary, a, metric), _stat(summary, b, metric)
        if math.isnan(ma) or math.isnan(mb):
            out.append(Finding(claim, name, None, "policies missing", "not measured"))
            return
        margin = math.hypot(0.0 if math.isnan(ca) else ca, 0.0 if math.isnan(cb) else cb)
        diff = ma - mb
        verdict = "yes" if diff > margin else "no — within noise" if diff >= -margin else "no — the opposite"
        out.append(Finding(claim, name, diff > margin,
                           f"{a} {ma:.2f} ± {ca:.2f} vs {b} {mb:.2f} ± {cb:.2f}", verdict))

    def close(claim: str, a: str, b: str, metric: str, tolerance: float | None) -> None:
        """``a`` and ``b`` agree: within ``tolerance`` (None: within their intervals)."""
        (ma, ca), (mb, cb) = _stat(summary, a, metric), _stat(summary, b, metric)
        if math.isnan(ma) or math.isnan(mb):
            out.append(Finding(claim, name, None, "policies missing", "not measured"))
            return
        bound = tolerance if tolerance is not None else math.hypot(
            0.0 if math.isnan(ca) else ca, 0.0 if math.isnan(cb) else cb)
        holds = abs(ma - mb) <= bound
        out.append(Finding(claim, name, holds, f"{a} {ma:.2f} ± {ca:.2f} vs {b} {mb:.2f} ± {cb:.2f}",
                           "yes" if holds else "no"))

    if env in ("cooking", "particle"):
        cmp("entropy blending raises the others' completion over task only", "entropy", "task",
            "others_completed")
        cmp("entropy blending raises the team reward over task only", "entropy", "task", "team_reward")
        close("the focal agent's completion stays within 5 points of task only", "entropy", "task",
              "focal_completed", 0.05)
        cmp("entropy weighting beats equal weighting (team reward)", "entropy", "equal", "team_reward")
    if env == "foraging":
        close("entropy and equal weighting tie (team reward)", "entropy", "equal", "team_reward", None)
    if env == "cooking":
        cmp(JOINT_CLAIM, "entropy", "joint", "team_reward")
    curve = summary.get("entropy", {}).get("gi_accuracy_by_time")
    if curve and goal_count > 1:  # with one goal there is nothing to infer
        points = [c for c in curve if c is not None]
        rises = len(points) >= 2 and points[-1] > points[0]
        out.append(Finding("goal-inference accuracy rises over the episode", name, rises,
                           f"first bin {points[0]:.2f} → last bin {points[-1]:.2f} "
                           f"(chance {1 / goal_count:.2f})" if points else "–",
                           "yes" if rises else "no"))
    return out


def _training_seeds(store: PolicyStore, env: str) -> int:
    seeds = {v.metadata.get("seed") for v in store.list_versions(env=env, limit=1000).items}
    return len({s for s in seeds if s is not None}) or 0


# -- GPL (issue #9): foraging with 5 agents, GPL beside the blending framework -------------------
# Self-contained: generate() calls gpl_section() once and adds what it returns; nothing above uses it.

GPL_SCENARIO = ("foraging", 5)
GPL_BESIDE = ("entropy", "equal", "task", "joint")
"""The methods GPL is compared with, each only if the zoo has its policies."""


def _gpl_cost_rows(store: PolicyStore, env: str, combo: tuple[str, ...]) -> list[str]:
    """Training-cost rows (wall time, env steps, episodes) from the versions' own metadata."""

    def latest(kind: str, goal: str | None) -> Any:
        """The version evaluated: the one ``production`` points at (None if there is none)."""
        from policy_store.errors import NotFoundError

        try:
            ref = f"{env}/{kind}/{goal}:production" if goal else f"{env}/{kind}:production"
            return store.get_version(ref)
        except NotFoundError:
            return None

    def cell(value: Any, fmt: str) -> str:
        return "–" if value is None else format(value, fmt)

    rows = []
    blend_wall = 0.0
    blend_steps = 0
    for label, kind, goal in (("task policy", "task", combo[0]),
                              ("interaction policy", "interaction", combo[0]),
                              ("goal-inference model (fit only; its recording is not timed)",
                               "goal_inference", None)):
        v = latest(kind, goal)
        if v is None:
            continue
        summary = v.metadata.get("summary", {})
        wall, steps = summary.get("wall_time_s"), summary.get("env_steps")
        episodes = summary.get("episodes", v.metadata.get("budget", {}).get("episodes"))
        blend_wall += float(wall or 0.0)
        blend_steps += int(steps or 0)
        rows.append(f"| blending: {label} | {v.ref} | {cell(wall, ',.0f')} | {cell(steps, ',')} | "
                    f"{cell(episodes, ',')} |")
    rows.append(f"| **blending framework, all of it** | — | **{blend_wall:,.0f}** | **{blend_steps:,}** "
                "| — |")
    for label, kind, goal in (("joint learner, this team", "joint", JOINT_GOAL_SEPARATOR.join(combo)),
                              ("**GPL**", "gpl", combo[0])):
        v = latest(kind, goal)
        if v is None:
            continue
        cost = v.metadata.get("training_cost") or v.metadata.get("summary", {})
        rows.append(f"| {label} | {v.ref} | {cell(cost.get('wall_time_s'), ',.0f')} | "
                    f"{cell(cost.get('env_steps'), ',')} | {cell(cost.get('episodes'), ',')} |")
    return rows


def gpl_section(store: PolicyStore, figures_dir: Path, out_dir: Path, *, episodes: int,
                seeds: tuple[int, ...]) -> tuple[str, list[Finding]]:
    """The "GPL" part of docs/results.md: GPL beside blending, the joint learner and task only on
    foraging with 5 agents (CIs over evaluation seeds), and the training cost of each."""
    env, agents = GPL_SCENARIO
    heading = f"## GPL: graph-based policy learning on {env}, {agents} agents\n\n"
    combo = COMBINATIONS[GPL_SCENARIO][0]
    present = {e.name for e in store.list_environments()}
    names = {p.name for p in store.list_policies(env=env)} if env in present else set()
    if f"{env}/gpl/{combo[0]}" not in names:
        return heading + "Not evaluated: the zoo has no GPL policy.\n", []
    beside = [m for m in _available(store, env, combo) if m in GPL_BESIDE]
    methods = ["gpl", *beside]
    scenario = trained_world(store, Scenario(env, agents, (combo,)))
    results = evaluate(store, scenario, methods=methods, episodes=episodes, seeds=seeds)
    target = figures_dir / f"{env}-{agents}-gpl"
    summary = write_report(target, scenario, results, title=f"{env}, {agents} agents: GPL")
    name = f"{env}, {agents} agents"
    findings = []
    for ahead, claim in (("gpl", "GPL is ahead of entropy blending (team reward)"),
                         ("joint", "the joint learner is ahead of entropy blending (team reward)")):
        if ahead not in summary or "entropy" not in summary:
            continue
        (ma, ca), (mb, cb) = _stat(summary, ahead, "team_reward"), _stat(summary, "entropy", "team_reward")
        margin = math.hypot(0.0 if math.isnan(ca) else ca, 0.0 if math.isnan(cb) else cb)
        diff = ma - mb
        verdict = "yes" if diff > margin else "no — within noise" if diff >= -margin else "no — the opposite"
        findings.append(Finding(claim, name, diff > margin,
                                f"{ahead} {ma:.2f} ± {ca:.2f} vs entropy {mb:.2f} ± {cb:.2f}", verdict))
    gpl_version = store.get_version(f"{env}/gpl/{combo[0]}:production")
    cost = gpl_version.metadata.get("training_cost", {})
    text = (heading
            + "The paper (Fig. 10) finds GPL and the joint learner ahead of entropy blending in foraging "
              "with 5 agents. GPL (`trainer/gpl.py`) was trained with at most "
              f"{cost.get('max_agents_in_training', '?')} agents present (on average "
              f"{cost.get('mean_agents_present', '?')}), teammates entering and leaving, and acts here "
              f"for agent_0 among {agents}; the others run their task policies. Training seeds: "
              f"{_training_seeds(store, env)}; "
              f"evaluation seeds: {len(seeds)}; {episodes} episodes per seed.\n\n"
            + _report_table(target, out_dir)
            + "\n### Training cost\n\n"
              "From each version's metadata (wall time on this shared 2-core machine, so indicative). "
              "Blending needs one task and one interaction policy per goal and one goal-inference model "
              "for any team; the joint learner is retrained per goal combination; GPL is one network "
              "for any team but must be retrained when the teammates' policies change.\n\n"
              "| what | version | wall time (s) | env steps | episodes |\n|---|---|---|---|---|\n"
            + "\n".join(_gpl_cost_rows(store, env, combo)) + "\n")
    return text, findings


def generate(zoo: Path, out: Path, *, episodes: int = 20, seeds: tuple[int, ...] = (0, 1, 2, 3, 4),
             environments: tuple[str, ...] | None = None) -> list[Finding]:
    """Evaluate the zoo and write ``out`` (Markdown) with its figures beside it; the findings."""
    figures_dir = out.parent / "results"
    findings: list[Finding] = []
    sections: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        store = PolicyStore.open(f"sqlite:///{tmp}/zoo.sqlite", f"{tmp}/artifacts", check_schema=False)
        store.upgrade()
        import_zoo(store, zoo, actor="results")
        present = {e.name for e in store.list_environments()}
        for (env, agents), combos in COMBINATIONS.items():
            if env not in present or (environments and env not in environments):
                continue
            runnable = [(c, _available(store, env, c)) for c in combos]
            runnable = [(c, m) for c, m in runnable if m]
            if not runnable:
                sections.append(f"### {env}, {agents} agents\n\nNot evaluated: the zoo lacks its policies.\n")
                continue
            methods = [m for m in METHODS if all(m in ms for _, ms in runnable)]
            options: dict[str, Any] = {"scenario": "interaction"} if env == "cooking" else {}
            scenario = trained_world(store, Scenario(env, agents, tuple(c for c, _ in runnable), options))
            results = evaluate(store, scenario, methods=methods, episodes=episodes, seeds=seeds)
            target = figures_dir / f"{env}-{agents}"
            summary = write_report(target, scenario, results)
            goal_count = len(store.get_environment(env).goals)
            found = _findings(env, agents, summary, goal_count)
            section = (f"### {env}, {agents} agents\n\nTraining seeds: "
                       f"{_training_seeds(store, env)}; evaluation seeds: {len(seeds)}; "
                       f"{episodes} episodes per combination per seed.\n\n"
                       + _report_table(target, out.parent))
            joint_combos = tuple(c for c, ms in runnable if "joint" in ms)
            if "joint" not in methods and joint_combos and any(f.claim == JOINT_CLAIM for f in found):
                # A joint learner serves only the combination it was trained for: compare it with
                # blending on that combination alone rather than leave the claim unmeasured.
                sub = Scenario(env, agents, joint_combos, scenario.env_options)
                sub_target = figures_dir / f"{env}-{agents}-joint"
                sub_summary = write_report(sub_target, sub, evaluate(
                    store, sub, methods=["entropy", "joint"], episodes=episodes, seeds=seeds))
                label = f"{env}, {agents} agents ({', '.join('+'.join(c) for c in joint_combos)})"
                found = [f for f in found if f.claim != JOINT_CLAIM] + [
                    Finding(f.claim, label, f.holds, f.figures, f.verdict)
                    for f in _findings(env, agents, sub_summary, goal_count) if f.claim == JOINT_CLAIM]
                section += (f"\nThe joint learner on the combination it was trained for ({label}):\n\n"
                            + _report_table(sub_target, out.parent))
            findings += found
            sections.append(section)
        gpl_text, gpl_findings = ("", []) if environments and GPL_SCENARIO[0] not in environments \
            else gpl_section(store, figures_dir, out.parent, episodes=episodes, seeds=seeds)
        findings += gpl_findings
        store.close()
    seed_list = ", ".join(map(str, seeds))
    lines = ["# Results: the paper's findings on our environments", "",
             "Regenerate with `coexist results --zoo zoo --out docs/results.md` "
             f"(episodes per combination per seed: {episodes}; evaluation seeds: {seed_list}).",
             "Figures are means over evaluation seeds ± the half-width of a 95% interval; a claim that one",
             "method beats another holds when the difference exceeds the two intervals combined.", "",
             "## Findings", "", "| claim | scenario | reproduced | measured |", "|---|---|---|---|"]
    for f in findings:
        verdict = f.verdict if f.holds else f"**{f.verdict}**"
        lines.append(f"| {f.claim} | {f.scenario} | {verdict} | {f.figures} |")
    notes = out.with_name(out.stem + "-notes.md")  # hand-written reading of the figures, kept
    if notes.exists():
        lines += ["", "## Reading the figures", "", f"(From `{notes.name}`, written by hand.)", "",
                  notes.read_text().strip()]
    lines += ["", "## Scenarios", "", *sections]
    if gpl_text:
        lines += ["", gpl_text]
    out.write_text("\n".join(lines) + "\n")
    return findings
