"""`coexist results`: the paper's experiments (§4) measured, and docs/results.md rendered from them.

Two steps, each a command:

- **measure** (``coexist results --figure N``): the scenarios figure N of the paper needs are
  played with the paper's protocol (:func:`trainer.evaluate.evaluate_training_seeds`: per training
  seed, 300 episodes — 100 setups × 3 goal combinations — the others' task policies from another
  training seed) on a store holding a plan's training seeds. Each scenario's figures go to one
  JSON file (``docs/figures/paper/<scenario>.json``): per method and training seed, the mean of
  every metric, with the seeds, episode counts, commit, wall time and the training's CPU-hours.
- **render** (``coexist results``): every claim of the paper (:data:`CLAIMS`, defined here with
  the scenarios) is tested on those files and docs/results.md is written from them
  (:mod:`trainer.verdicts`).
"""

from __future__ import annotations

import datetime as dt
import functools
import json
import math
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.entities import JOINT_GOAL_SEPARATOR, PolicyVersion
from policy_store.errors import StoreError
from policy_store.store import PolicyStore
from trainer.evaluate import (
    METRICS,
    SEED_ALIAS,
    EpisodeResult,
    Scenario,
    alias_training_seeds,
    evaluate_training_seeds,
    trained_world,
)
from trainer.independent import PARTNER_ALIAS
from trainer.runner import code_revision

FORMAT = "coexist.results/1"
EPISODES_PER_SEED = 300
"""The paper's 100 environment setups × 3 task combinations per training seed (§4), spread evenly
over a scenario's goal combinations."""


@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario of the paper's evaluation: who is present and with which goals (agent_0 first)."""

    key: str
    env: str
    n_agents: int
    combinations: tuple[tuple[str, ...], ...]
    methods: tuple[str, ...] = ("entropy", "equal", "task", "perfect_gi", "joint")
    env_options: dict[str, Any] = field(default_factory=dict)
    partners: str | None = None
    """The alias the others' task policies come from (None: the next training seed's)."""

    def scenario(self) -> Scenario:
        return Scenario(self.env, self.n_agents, self.combinations, dict(self.env_options))


# Cooking's left room cooks the first three recipes, its right room the other four
# (docs/env-cooking.md); the evaluation plays the interaction layout (one of each right-side
# agent's ingredients reachable only from the left, §4). Particle's five scenarios with four
# others are the paper's "5 scenarios" (§4); foraging has one goal, so one combination.
SCENARIOS: dict[str, ScenarioSpec] = {s.key: s for s in (
    ScenarioSpec("cooking-2", "cooking", 2, (("tomato_lettuce", "bread_carrot"),
                                             ("cucumber_onion", "bread_banana"),
                                             ("apple_watermelon", "bread_pepper")),
                 env_options={"scenario": "interaction"}),
    ScenarioSpec("cooking-2-sb3", "cooking", 2, (("tomato_lettuce", "bread_carrot"),
                                                 ("cucumber_onion", "bread_banana"),
                                                 ("apple_watermelon", "bread_pepper")),
                 env_options={"scenario": "interaction"}, partners=PARTNER_ALIAS),
    ScenarioSpec("cooking-4", "cooking", 4, (("tomato_lettuce", "bread_carrot", "bread_banana",
                                              "bread_pepper"),), env_options={"scenario": "interaction"}),
    ScenarioSpec("particle-2", "particle", 2, (("a0", "e4"), ("c2", "b1"), ("d3", "a4"))),
    ScenarioSpec("particle-5", "particle", 5, (("b1", "c3", "d0", "a4", "e2"),
                                               ("a0", "b2", "c4", "d1", "e3"),
                                               ("e0", "d2", "c1", "b4", "a3"),
                                               ("a2", "b0", "c3", "d4", "e1"),
                                               ("c0", "a1", "e4", "b3", "d2"))),
    ScenarioSpec("particle-2-sb3", "particle", 2, (("a0", "e4"), ("c2", "b1"), ("d3", "a4")),
                 partners=PARTNER_ALIAS),
    ScenarioSpec("foraging-2", "foraging", 2, (("collect_food",) * 2,)),
    ScenarioSpec("foraging-2-sb3", "foraging", 2, (("collect_food",) * 2,), partners=PARTNER_ALIAS),
    ScenarioSpec("foraging-5", "foraging", 5, (("collect_food",) * 5,),
                 methods=("entropy", "equal", "task", "perfect_gi", "joint", "gpl")),
)}


@dataclass(frozen=True)
class Claim:
    """One finding of the paper: method ``a`` against ``b`` on ``metric`` in a scenario."""

    figure: str
    scenario: str
    text: str
    a: str
    b: str
    metric: str
    expected: str
    """``greater`` (a > b), ``less`` (a < b) or ``equal`` (a ≈ b within ``margin``)."""
    paper: str
    """What the paper reports, in its own words and numbers."""
    margin: float | None = None
    """For ``equal``: the equivalence margin, absolute (completion) or, with ``relative``, a
    fraction of |mean(b)|."""
    relative: bool = False


_OUTPERFORM = "Fig. 10 / §4.3: \"outperform the joint learning approach\""


TRAINING = {f"training-{env}": env for env in ("cooking", "particle", "foraging")}
"""Fig. 5's "scenarios": the training curves a plan's seeds recorded, per environment."""
CURVE_POINTS = 50
"""Each seed's training curve is kept as this many means of consecutive episodes."""


def _claims() -> tuple[Claim, ...]:
    out: list[Claim] = []
    for key in TRAINING:
        for kind in ("task", "interaction"):
            out.append(Claim("5", key, f"the {kind} learners' return rises over training (last tenth "
                             "of the episodes against the first)", "last_tenth", "first_tenth",
                             f"{kind}_return", "greater",
                             "Fig. 5: the task and interaction learners' reward rises (10 seeds)"))
    for env, scen in (("cooking", "cooking-2"), ("cooking", "cooking-2-sb3"), ("particle", "particle-2"),
                      ("particle", "particle-2-sb3")):
        out += [
            Claim("7", scen, "entropy blending completes the focal task more often than the joint learner",
                  "entropy", "joint", "focal_completed", "greater",
                  "Fig. 7: blending outperforms the joint learner for the individual agent"
                  + (" (cooking)" if env == "cooking" else " (particle: \"similar trends\")")),
            Claim("7", scen, "entropy blending raises the other's completion above the joint learner's",
                  "entropy", "joint", "others_completed", "greater",
                  "Fig. 7: … and for the team" + (", joint \"much worse\"" if env == "cooking" else "")),
            Claim("7", scen, "the focal agent completes as often as with its task policy alone "
                  "(within 5 points)", "entropy", "task", "focal_completed", "equal",
                  "Fig. 7: \"close to an ego agent, indicated by the red line\"", margin=0.05),
        ]
    out += [
        Claim("8", "cooking-2", "entropy blending beats the joint learner on team reward",
              "entropy", "joint", "team_reward", "greater", "Fig. 8 / §4.1: significant, p = 0.0"),
        Claim("8", "cooking-2", "perfect goal inference beats inferred goals on team reward",
              "perfect_gi", "entropy", "team_reward", "greater", "Fig. 8 / §4.2: significant, p = 0.02"),
        Claim("8", "particle-2", "perfect goal inference and inferred goals tie on team reward "
              "(within 1%)", "perfect_gi", "entropy", "team_reward", "equal",
              "Fig. 8 / §4.2: \"only a small 0.08% improvement\"", margin=0.01, relative=True),
        Claim("8", "particle-2", "the joint learner and entropy blending tie on team reward (within 1%)",
              "joint", "entropy", "team_reward", "equal",
              "Fig. 8 / §4.2: \"only a small 0.08% improvement\"", margin=0.01, relative=True),
        Claim("10", "cooking-4", "entropy blending beats the joint learner on team reward, 4 agents",
              "entropy", "joint", "team_reward", "greater", _OUTPERFORM),
        Claim("10", "particle-5", "entropy blending beats the joint learner on team reward, 5 agents",
              "entropy", "joint", "team_reward", "greater", _OUTPERFORM),
        Claim("10", "foraging-5", "GPL beats entropy blending on team reward, 5 agents",
              "gpl", "entropy", "team_reward", "greater", "Fig. 10 / §4.3: significant, p = 0.0"),
        Claim("10", "foraging-5", "the joint learner beats entropy blending on team reward, 5 agents",
              "joint", "entropy", "team_reward", "greater", "Fig. 10 / §4.3: significant, p = 0.0"),
        Claim("10", "foraging-5", "entropy blending is slower than the task policy alone (steps)",
              "entropy", "task", "steps", "greater",
              "§4.3: \"the increased entropy caused slower execution times\""),
    ]
    for scen in ("cooking-2", "particle-2"):
        out.append(Claim("11", scen, "entropy weighting beats equal weighting on team reward",
                         "entropy", "equal", "team_reward", "greater",
                         "Fig. 11 / §4.4: \"a performance difference\" in cooking and particle"))
    for scen in ("foraging-2", "foraging-2-sb3"):
        out.append(Claim("11", scen, "entropy and equal weighting tie on team reward (within 5%)",
                         "entropy", "equal", "team_reward", "equal",
                         "Fig. 11 / §4.4: the difference is shown in cooking and particle only",
                         margin=0.05, relative=True))
    for scen in ("cooking-2", "particle-2"):
        out.append(Claim("9", scen, "goal-inference accuracy is higher at 50–60% of the episode than "
                         "in its first tenth", "gi_bin_5", "gi_bin_0", "gi", "greater",
                         "Fig. 9: \"lowest [at the start] and then increases … until about 60%\""))
    return tuple(out)


CLAIMS = tuple(sorted(_claims(), key=lambda c: int(c.figure)))
FIGURES: dict[str, tuple[str, ...]] = {}
for _c in CLAIMS:
    FIGURES.setdefault(_c.figure, ())
    if _c.scenario not in FIGURES[_c.figure]:
        FIGURES[_c.figure] += (_c.scenario,)
FIGURE_TITLES = {
    "5": "Training: the task and interaction learners' return over episodes",
    "7": "Completion rate, one other agent (entropy blending, joint learner, task only)",
    "8": "Reward with task uncertainty, one other agent (entropy, joint, perfect goal inference)",
    "9": "Goal-inference accuracy over normalised episode time",
    "10": "Scaling: 4 agents in cooking, 5 in particle and LBF (entropy, joint, perfect GI, GPL)",
    "11": "Entropy-based against equal weighting",
}


# -- measuring ----------------------------------------------------------------------------------


def method_needs(spec: ScenarioSpec) -> dict[str, list[tuple[str, str]]]:
    """Per method of the scenario: the (kind, goal) of every policy its training seeds must have."""
    goals = sorted({g for c in spec.combinations for g in c})
    others = sorted({g for c in spec.combinations for g in c[1:]})
    need: dict[str, list[tuple[str, str]]] = {
        "task": [("task", g) for g in goals],
        "perfect_gi": [("task", g) for g in goals] + [("interaction", g) for g in others],
    }
    need["entropy"] = need["perfect_gi"] + [("goal_inference", "")]
    need["equal"] = need["entropy"]
    need["joint"] = [("task", g) for g in goals] + [
        ("joint", JOINT_GOAL_SEPARATOR.join(c)) for c in spec.combinations]
    need["gpl"] = [("task", g) for g in goals] + [("gpl", c[0]) for c in spec.combinations]
    return {m: need[m] for m in spec.methods}


def available_methods(store: PolicyStore, spec: ScenarioSpec,
                      seeds: Sequence[int]) -> tuple[list[str], dict[str, str]]:
    """The methods of ``spec`` whose policies every training seed has; why each other one is not."""
    env = spec.env

    @functools.cache  # the methods need overlapping policies: ask the store once each
    def has(kind: str, goal: str, seed: int) -> bool:
        name = f"{env}/{kind}/{goal}" if goal else f"{env}/{kind}"
        try:
            store.resolve(name, SEED_ALIAS.format(seed))
            return True
        except StoreError:
            return False

    need = method_needs(spec)
    others = sorted({g for c in spec.combinations for g in c[1:]})
    if spec.partners is not None:  # the others' task policies, from another method
        absent = []
        for g in others:
            try:
                store.resolve(f"{env}/task/{g}", spec.partners)
            except StoreError:
                absent.append(g)
        if absent:
            why = (f"{env}/task/{absent[0]} has no version aliased {spec.partners!r} (the independent "
                   "partners: python -m trainer.independent)")
            return [], {m: why for m in spec.methods}
    methods, missing = [], {}
    for method in spec.methods:
        lacking = [(k, g, s) for k, g in need[method] for s in seeds if not has(k, g, s)]
        if lacking:
            k, g, s = lacking[0]
            seeds_lacking = sorted({s for _, _, s in lacking})
            missing[method] = (f"{env}/{k}{'/' + g if g else ''} has no version of training seed {s} "
                               f"({len(seeds_lacking)} of {len(seeds)} seeds lack a policy it needs)")
        else:
            methods.append(method)
    return methods, missing


def _aliased(store: PolicyStore, name: str, alias: str) -> PolicyVersion | None:
    """The version ``alias`` points at, or None where it points at none."""
    try:
        return store.resolve(name, alias)
    except StoreError:
        return None


def _cpu_seconds(meta: dict[str, Any]) -> float:
    """One version's core-seconds: its job's wall time (a joint job's ``training_cost``, any
    other's ``summary``) shared among its seed batch, plus its critic calibration."""
    cost = meta.get("training_cost") or meta.get("summary") or {}
    batch = int((meta.get("seed_batch") or {}).get("size") or 1)
    wall = float(cost.get("wall_time_s") or 0.0) / max(batch, 1)
    return wall + float((meta.get("critic_calibration") or {}).get("wall_time_s") or 0.0)


def training_cost(store: PolicyStore, env: str, seeds: Sequence[int], plan: str | None,
                  policies: Collection[tuple[str, str]] | None = None,
                  partners: str | None = None) -> dict[str, Any]:
    """CPU-hours of the training seeds' versions (every restart attempt and calibration counted),
    from their metadata: each job ran on one core, and the seeds of a seed batch shared one
    process, so a batched version's wall time is divided by its batch's size. ``policies``: only
    these (kind, goal) (a scenario's: what its methods played); ``partners``: also the versions
    of those task policies this alias points at (the independent partners), as their own kind."""
    total, versions = 0.0, 0
    by_kind: dict[str, float] = {}
    for policy in store.list_policies(env=env):
        if policies is not None and (policy.kind.value, policy.goal) not in policies:
            continue
        charged: list[tuple[str, PolicyVersion]] = []
        if partners is not None and policy.kind.value == "task":
            partner = _aliased(store, policy.name, partners)
            if partner is not None:
                charged.append(("partners", partner))
        for seed in seeds:
            v = _aliased(store, policy.name, SEED_ALIAS.format(seed))
            if v is not None and (plan is None or (v.metadata.get("plan") or {}).get("name") == plan):
                charged.append((policy.kind.value, v))
        for kind, v in charged:
            wall = _cpu_seconds(v.metadata)
            total += wall
            versions += 1
            by_kind[kind] = by_kind.get(kind, 0.0) + wall
    return {"cpu_hours": round(total / 3600, 3), "versions": versions,
            "cpu_hours_by_kind": {k: round(v / 3600, 3) for k, v in sorted(by_kind.items())}}


def per_seed_means(results: Sequence[EpisodeResult], seeds: Sequence[int]) -> dict[str, Any]:
    """One method's episodes reduced to per-training-seed means (what every test runs on)."""
    def mean(values: list[float]) -> float:
        kept = [v for v in values if not math.isnan(v)]
        return float(np.mean(kept)) if kept else math.nan

    out: dict[str, Any] = {"episodes": len(results), "per_seed": {}}
    for metric in (*METRICS, "steps", "mean_task_weight"):
        out["per_seed"][metric] = [mean([float(getattr(r, metric)) for r in results if r.seed == s])
                                   for s in seeds]
    hits = [np.sum([r.gi_hits for r in results if r.seed == s], axis=0).tolist() for s in seeds]
    counts = [np.sum([r.gi_counts for r in results if r.seed == s], axis=0).tolist() for s in seeds]
    if any(sum(c) for c in counts):
        out["gi_hits_per_seed"], out["gi_counts_per_seed"] = hits, counts
    return out


def _speed_link(results: Sequence[EpisodeResult]) -> dict[str, Any] | None:
    """§4.3's link between the task policy's entropy and slower execution, over entropy-blending
    episodes: Spearman's ρ between an episode's mean normalised task-policy entropy (1 − w_t) and
    its length."""
    from scipy import stats as sps

    mine = [r for r in results if r.method == "entropy" and not math.isnan(r.mean_task_weight)]
    if len(mine) < 3:
        return None
    entropy = [1.0 - r.mean_task_weight for r in mine]
    steps = [r.steps for r in mine]
    if len(set(entropy)) < 2 or len(set(steps)) < 2:  # no rank correlation is defined
        rho_value, p_value = math.nan, math.nan
    else:
        rho = sps.spearmanr(entropy, steps)
        rho_value, p_value = float(rho.statistic), float(rho.pvalue)
    return {"test": "spearman", "rho": rho_value, "p": p_value, "n": len(mine),
            "mean_entropy": float(np.mean(entropy)), "mean_steps": float(np.mean(steps))}


def _curve(values: Sequence[float], points: int = CURVE_POINTS) -> list[float]:
    chunks = np.array_split(np.asarray(values, dtype=np.float64), min(points, len(values)))
    return [float(c.mean()) for c in chunks]


def measure_training(store: PolicyStore, env: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Fig. 5's figures: per kind and training seed, the return over training averaged over the
    kind's goals (each version's ``metadata.curves.episode_return``, at the ``seed-<s>`` alias),
    as :data:`CURVE_POINTS` means, and the mean of its first and last tenth of episodes."""
    kinds: dict[str, Any] = {}
    for kind in ("task", "interaction"):
        per_seed_curves, first, last, goals = [], [], [], 0
        for seed in seeds:
            curves = []
            for policy in store.list_policies(env=env, kind=kind):
                try:
                    v = store.resolve(policy.name, SEED_ALIAS.format(seed))
                except StoreError:
                    continue
                returns = (v.metadata.get("curves") or {}).get("episode_return")
                if isinstance(returns, list) and len(returns) >= 10:
                    curves.append(np.asarray(returns, dtype=np.float64))
            if not curves:
                continue
            n = min(len(c) for c in curves)
            mean = np.mean([c[:n] for c in curves], axis=0)
            tenth = max(1, n // 10)
            per_seed_curves.append(_curve(mean.tolist()))
            first.append(float(mean[:tenth].mean()))
            last.append(float(mean[-tenth:].mean()))
            goals = max(goals, len(curves))
        if per_seed_curves:
            kinds[kind] = {"curve_per_seed": per_seed_curves, "first_tenth": first, "last_tenth": last,
                           "goals": goals, "seeds": len(per_seed_curves)}
    return kinds


def measure(store: PolicyStore, keys: Sequence[str], out_dir: Path, *, plan: str | None = None,
            episodes_per_seed: int = EPISODES_PER_SEED, seeds: Sequence[int] | None = None,
            progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Play each scenario in ``keys`` whose environment ``store`` holds, with the paper's protocol;
    one figures file each in ``out_dir``. Returns the files written (scenarios the store cannot
    play are passed over; an empty result means nothing could be measured)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    present = {e.name for e in store.list_environments()}
    written: dict[str, Path] = {}
    aliased: dict[str, list[int]] = {}
    for key in keys:
        env = TRAINING.get(key) or SCENARIOS[key].env
        if env not in present:
            continue
        if env not in aliased:
            aliased[env] = alias_training_seeds(store, env, plan=plan)
        found = aliased[env]
        use = [s for s in (seeds if seeds is not None else found) if s in found]
        if len(use) < 2:
            if progress:
                progress(f"{key}: {len(use)} training seed(s) in the store; the protocol needs two or more")
            continue
        if key in TRAINING:
            kinds = measure_training(store, env, use)
            if not kinds:
                continue
            path = out_dir / f"{key}.json"
            path.write_text(json.dumps({
                "format": FORMAT, "scenario": key, "env": env, "training_seeds": list(use), "plan": plan,
                "when": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "commit": code_revision(),
                "training": training_cost(store, env, use, plan), "kinds": kinds}, indent=1) + "\n")
            written[key] = path
            continue
        spec = SCENARIOS[key]
        methods, missing = available_methods(store, spec, use)
        if not methods:
            continue
        per_combo = max(1, episodes_per_seed // len(spec.combinations))
        scenario = trained_world(store, spec.scenario(), SEED_ALIAS.format(use[0]))
        t0 = time.perf_counter()
        results = evaluate_training_seeds(store, scenario, use, methods=methods, setups=per_combo,
                                          partners=spec.partners)
        wall = time.perf_counter() - t0
        payload = {
            "format": FORMAT, "scenario": key, "env": spec.env, "n_agents": spec.n_agents,
            "combinations": [list(c) for c in spec.combinations], "env_options": scenario.env_options,
            "training_seeds": list(use),
            "training": training_cost(store, spec.env, use, plan,
                                      policies={p for m in methods for p in method_needs(spec)[m]},
                                      partners=spec.partners),
            "partners": (f"the task policies aliased {spec.partners!r}" if spec.partners
                         else "the task policies of the next training seed"),
            "episodes_per_seed_per_combination": per_combo, "plan": plan,
            "when": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "commit": code_revision(),
            "wall_time_s": round(wall, 1), "episodes": len(results),
            "episodes_per_s": round(len(results) / wall, 1) if wall > 0 else None,
            "methods": {m: per_seed_means([r for r in results if r.method == m], use) for m in methods},
            "missing_methods": missing,
        }
        link = _speed_link(results)
        if link is not None:
            payload["entropy_and_steps"] = link
        path = out_dir / f"{key}.json"
        path.write_text(json.dumps(payload, indent=1) + "\n")
        written[key] = path
        if progress:
            progress(f"{key}: {len(results)} episodes in {wall:.0f} s → {path}")
    return written


def figure_scenarios(figure: str) -> tuple[str, ...]:
    """The scenarios figure ``figure`` needs (``all``: every scenario)."""
    if figure == "all":
        return (*TRAINING, *SCENARIOS)
    if figure not in FIGURES:
        raise ValueError(f"unknown figure {figure!r}; the paper's figures measured here: "
                         f"{', '.join(sorted(FIGURES, key=int))} (or all)")
    return FIGURES[figure]
