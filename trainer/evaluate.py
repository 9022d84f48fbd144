"""Batch evaluation: does the blended agent do its own job and help the others? (the paper's §4)

Many episodes run in lockstep. Every step, the focal agent (``agent_0``) asks the service for its
action — in process through the same :class:`service.engine.Engine`, or over REST
(``/v1/act/batch``) or gRPC (``ActBatch``) — one batch for all running episodes; the other agents
run their own task policies (from the store, sampled, seeded). Methods:

- ``entropy`` — the paper's blending, goals inferred by the GI model from each other's history;
- ``equal`` — the ablation (w_t = ½, weights = goal probabilities);
- ``task`` — the task policy alone (no regard for the others);
- ``perfect_gi`` — entropy blending told the others' true goals;
- ``joint`` — the joint-reward learner for that exact goal combination (``env/joint/a+b+...``);
- ``gpl`` — the GPL baseline (``env/gpl/<focal goal>``, ``trainer/gpl/``), acting greedily in
  this process from the task views of every agent present, one LSTM state per agent and episode.

Metrics per episode: completion of the focal agent and of the others, the focal agent's and the
team's reward, its length, the mean task weight w_t the service answered with, and, for methods
that infer goals, whether the most probable inferred goal was the true one, in 10 bins of the
episode's own normalised time (step t of an episode of T steps falls in bin ⌊10·t/T⌋, as the
paper's Fig. 9 normalises "episodes of different lengths"). Per method they are averaged per seed
and given with a 95% confidence interval over seeds (Student's t).

The paper's protocol (§4: per training seed, 100 setups × 3 goal combinations, the others trained
independently of the focal agent's helpers) is :func:`evaluate_training_seeds`: the focal agent's
policies are those of training seed *s* (alias ``seed-<s>``, :func:`alias_training_seeds`), the
others' task policies those of the next training seed.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.entities import JOINT_GOAL_SEPARATOR, PolicyVersion
from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
from policy_store.store import PolicyStore
from policy_store.worlds import trained_options
from service.schema import ActRequest, ActResponse, OtherAgent
from trainer import envs, stats
from trainer.config import SEED_ALIAS

METHODS = ("entropy", "equal", "task", "perfect_gi", "joint")
"""The blending framework and its baselines: what runs when no methods are named."""
KNOWN_METHODS = (*METHODS, "gpl")
"""Everything ``methods`` may name; ``gpl`` (trainer/gpl/) only on request."""
FOCAL = "agent_0"
TIME_BINS = 10
_MODES = {"entropy": "entropy", "equal": "equal", "task": "task", "perfect_gi": "entropy"}


@dataclass(frozen=True)
class Scenario:
    """What is evaluated: an environment, how many agents, which goal combinations (agent_0 first)."""

    env: str
    n_agents: int
    combinations: tuple[tuple[str, ...], ...]
    env_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError("n_agents must be at least 1")
        for combo in self.combinations:
            if len(combo) != self.n_agents:
                raise ValueError(f"goal combination {combo} names {len(combo)} goals for "
                                 f"{self.n_agents} agents")


def trained_world(store: PolicyStore, scenario: Scenario, alias: str = "production") -> Scenario:
    """``scenario`` played in the world its task policies were trained in (:func:`trained_options`;
    the scenario's own ``env_options`` win)."""
    goals = [g for combo in scenario.combinations for g in combo]
    options = trained_options(store, scenario.env, goals, alias, scenario.env_options)
    if options == scenario.env_options:
        return scenario
    return Scenario(scenario.env, scenario.n_agents, scenario.combinations, options)


@dataclass
class EpisodeResult:
    """One episode of one method."""

    method: str
    seed: int
    combination: tuple[str, ...]
    focal_completed: bool
    others_completed: float
    focal_reward: float
    team_reward: float
    steps: int
    gi_hits: list[float] = field(default_factory=list)
    gi_counts: list[int] = field(default_factory=list)
    mean_task_weight: float = math.nan
    """The mean over the focal agent's steps of the w_t the service answered with (1 − the task
    policy's normalised entropy under entropy blending; ½ under equal; 1 task only)."""
    partner_seed: int | None = None
    """The training seed of the others' task policies, when it is not ``seed``'s own."""


Step = Callable[[list[ActRequest]], list[ActResponse]]


def in_process(store: PolicyStore) -> Step:
    """Steps answered by an engine in this process."""
    from service.engine import Engine

    engine = Engine(store)
    return engine.act_batch


def over_rest(url: str, token: str | None = None) -> Step:
    """Steps answered by a service's ``/v1/act/batch``."""
    from service.client import RestClient

    client = RestClient(url, token=token, timeout=120)
    return client.act_batch


def over_grpc(target: str, token: str | None = None) -> Step:
    """Steps answered by a service's gRPC ``ActBatch``."""
    from service.grpc.client import GrpcClient

    client = GrpcClient(target, token=token, timeout=120)
    return client.act_batch


class _TaskPolicies:
    """The others' task policies (at ``partner_alias``) and the focal agent's joint learner or GPL
    network (at ``alias``), loaded once from the store."""

    def __init__(self, store: PolicyStore, env: str, alias: str, partner_alias: str) -> None:
        self.store, self.env, self.alias, self.partner_alias = store, env, alias, partner_alias
        self._nets: dict[str, FastNetwork] = {}
        self._gpl: dict[str, Any] = {}

    def network(self, kind: str, goal: str) -> FastNetwork:
        alias = self.partner_alias if kind == "task" else self.alias
        key = f"{self.env}/{kind}/{goal}:{alias}"
        if key not in self._nets:
            loaded = self.store.load(key)
            self._nets[key] = FastNetwork(parse_spec(loaded.version.spec), loaded.tensors)
        return self._nets[key]

    def gpl(self, goal: str) -> Any:
        """The GPL network for the focal goal (``trainer.gpl.GPLNetwork``), loaded once."""
        from trainer.gpl import load_network

        key = f"{self.env}/gpl/{goal}:{self.alias}"
        if key not in self._gpl:
            loaded = self.store.load(key)
            self._gpl[key] = load_network(loaded.version.spec, loaded.tensors)
        return self._gpl[key]


def evaluate(store: PolicyStore, scenario: Scenario, *, methods: Sequence[str] = METHODS,
             episodes: int = 10, seeds: Sequence[int] = (0,), step: Step | None = None,
             alias: str = "production", batch: int = 32, partner_alias: str | None = None,
             progress: Callable[[str, int, int], None] | None = None) -> list[EpisodeResult]:
    """Run ``episodes`` per combination per seed for each method; every episode's result.

    The focal agent's policies are resolved at ``alias``; the others' task policies at
    ``partner_alias`` (default: ``alias``).
    """
    unknown = [m for m in methods if m not in KNOWN_METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(KNOWN_METHODS)}")
    step = step or in_process(store)
    scenario = trained_world(store, scenario, alias)
    policies = _TaskPolicies(store, scenario.env, alias, partner_alias or alias)
    results: list[EpisodeResult] = []
    total = len(methods) * len(seeds) * len(scenario.combinations) * episodes
    done = 0
    for method in methods:
        for seed in seeds:
            for c, combo in enumerate(scenario.combinations):
                for start in range(0, episodes, batch):
                    count = min(batch, episodes - start)
                    episode_seeds = [seed * 1_000_003 + c * 10_007 + start + k for k in range(count)]
                    results += _run_lockstep(scenario, combo, method, seed, episode_seeds, step,
                                             policies, alias)
                    done += count
                    if progress is not None:
                        progress(method, done, total)
    return results


def alias_training_seeds(store: PolicyStore, env: str, *, plan: str | None = None,
                         actor: str = "evaluate") -> list[int]:
    """Point ``seed-<s>`` at each policy's newest version trained with seed *s*; the seeds found.

    A plan with ``seeds = [0, …, 9]`` registers one version per seed of every policy (its seed in
    ``metadata.seed``); the service resolves policies by alias, so evaluating seed *s* needs an
    alias per seed. The trainer sets ``seed-<s>`` as it registers, so this matters where another
    plan has trained the same policies since, or for versions registered before it did. With
    ``plan``, only versions that plan trained count (``metadata.plan.name``). Deprecated versions
    are passed over.
    """
    newest: dict[tuple[str, int], PolicyVersion] = {}
    token = None
    while True:
        page = store.list_versions(env=env, include_deprecated=False, limit=500, page_token=token)
        for v in page.items:
            seed = v.metadata.get("seed")
            made_by = (v.metadata.get("plan") or {}).get("name")
            if not isinstance(seed, int) or (plan is not None and made_by != plan):
                continue
            newest[(v.policy.name, seed)] = v  # registration order: the last one is the newest
        token = page.next_token
        if token is None:
            break
    for (name, seed), v in sorted(newest.items()):
        alias = SEED_ALIAS.format(seed)
        if alias not in v.aliases:
            store.set_alias(name, alias, v.number, actor=actor)
    return sorted({seed for _, seed in newest})


def evaluate_training_seeds(store: PolicyStore, scenario: Scenario, training_seeds: Sequence[int], *,
                            methods: Sequence[str] = METHODS, setups: int = 100, batch: int = 100,
                            partners: str | None = None,
                            progress: Callable[[str, int, int], None] | None = None
                            ) -> list[EpisodeResult]:
    """The paper's protocol (§4): for each training seed *s*, ``setups`` episodes per goal
    combination, the focal agent's policies (task, interaction, goal inference, joint, GPL) those
    of seed *s* and the others' task policies those of the next seed in ``training_seeds``
    (cyclically), so that the partners were not the ones the helpers and the GI model trained
    beside. ``partners`` names an alias to take every seed's partners from instead (e.g. ``sb3``,
    task policies trained by another method: ``trainer.independent``). Needs
    :func:`alias_training_seeds` first. Each result's ``seed`` is its training seed.
    """
    seeds = list(training_seeds)
    if len(seeds) < 2:
        raise ValueError("partners from another training seed need at least two training seeds")
    results: list[EpisodeResult] = []
    for i, seed in enumerate(seeds):
        partner = seeds[(i + 1) % len(seeds)]
        found = evaluate(store, scenario, methods=methods, episodes=setups, seeds=(seed,),
                         alias=SEED_ALIAS.format(seed),
                         partner_alias=partners or SEED_ALIAS.format(partner), batch=batch,
                         progress=progress)
        for r in found:
            r.partner_seed = None if partners else partner
        results += found
    return results


def _run_lockstep(scenario: Scenario, combo: tuple[str, ...], method: str, seed: int,
                  episode_seeds: list[int], step: Step, policies: _TaskPolicies,
                  alias: str) -> list[EpisodeResult]:
    worlds = []
    for s in episode_seeds:
        env = envs.make(scenario.env, n_agents=scenario.n_agents, **scenario.env_options)
        env.reset(seed=s, options={"goals": list(combo)})  # the contract every env keeps
        rng = np.random.default_rng(s)
        others = {f"agent_{i}": PolicyActor(policies.network("task", combo[i]), rng)
                  for i in range(1, scenario.n_agents)}
        worlds.append(_World(env, others, combo, s, rng))
    joint = (policies.network("joint", JOINT_GOAL_SEPARATOR.join(combo))
             if method == "joint" else None)
    gpl, coordinates = None, False
    if method == "gpl":
        from trainer.gpl import GPLActor

        network = policies.gpl(combo[0])
        gpl = GPLActor(network, len(worlds), scenario.n_agents)
        coordinates = len(network.spec.input_shape) == 1  # a 1-D input reads coordinates
        env = worlds[0].env
        if coordinates and network.spec.input_size != env.coordinate_size:
            raise ValueError(f"the GPL network reads {network.spec.input_size} coordinates, the "
                             f"scenario's foraging has {env.food_count} foods "
                             f"({env.coordinate_size} coordinates)")
    row = {id(w): k for k, w in enumerate(worlds)}
    while any(w.running for w in worlds):
        live = [w for w in worlds if w.running]
        focal_live = [w for w in live if FOCAL in w.env.agents]
        actions: dict[int, int] = {}
        if joint is not None:
            for w in focal_live:
                actions[id(w)] = PolicyActor(joint, w.rng)(w.env.task_observation(FOCAL))
        elif gpl is not None:
            if focal_live:
                team = [w.team(coordinates=coordinates) for w in focal_live]
                chosen = gpl.act([row[id(w)] for w in focal_live], np.stack([v for v, _ in team]),
                                 np.stack([m for _, m in team]))
                for w, a in zip(focal_live, chosen, strict=True):
                    actions[id(w)] = int(a)
        elif focal_live:
            answers = step([w.request(method, alias) for w in focal_live])
            for w, answer in zip(focal_live, answers, strict=True):
                actions[id(w)] = answer.action
                # perfect_gi is told the goals: nothing inferred to score
                w.record(answer, score_inference=method != "perfect_gi")
        for w in live:
            w.advance(actions.get(id(w)))
    return [w.result(method, seed) for w in worlds]


class _World:
    """One running episode and its bookkeeping."""

    def __init__(self, env: Any, others: dict[str, PolicyActor], combo: tuple[str, ...], seed: int,
                 rng: np.random.Generator) -> None:
        self.env, self.others, self.combo, self.seed, self.rng = env, others, combo, seed, rng
        self.t = 0
        self.rewards = {a: 0.0 for a in env.possible_agents}
        self.completed = {a: False for a in env.possible_agents}
        self._gi: list[tuple[int, float, int]] = []  # (step, hits, guesses), binned at the end
        self._task_weights: list[float] = []

    @property
    def running(self) -> bool:
        return bool(self.env.agents)

    def request(self, method: str, alias: str) -> ActRequest:
        others = []
        for agent in self.env.agents:
            if agent == FOCAL:
                continue
            view = self.env.interaction_observation(FOCAL, agent)
            goal = self.combo[int(agent.split("_")[1])]
            if method == "perfect_gi":
                others.append(OtherAgent(agent, view, goal=goal))
            else:
                history = list(self.env.goal_inference_observation(agent))
                others.append(OtherAgent(agent, view, history=history))
        return ActRequest(self.env_name, self.combo[0], self.env.task_observation(FOCAL), others,
                          mode=_MODES[method], sample=True, seed=int(self.rng.integers(2**62)),
                          alias=alias)

    def team(self, *, coordinates: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Every agent's task view, or with ``coordinates`` its coordinates (zeros for those not
        present), and who is present, agent_0 first: what GPL reads each step."""
        present = np.array([a in self.env.agents for a in self.env.possible_agents])
        observe = self.env.coordinate_observation if coordinates else self.env.task_observation
        views = [observe(a) if p else None
                 for a, p in zip(self.env.possible_agents, present, strict=True)]
        shape = next(v for v in views if v is not None).shape
        return (np.stack([np.zeros(shape, np.float32) if v is None else v for v in views]), present)

    @property
    def env_name(self) -> str:
        return str(self.env.spec().name)

    def record(self, answer: ActResponse, *, score_inference: bool) -> None:
        """Keep the answer's w_t and, with ``score_inference``, whether it guessed each goal."""
        self._task_weights.append(float(answer.task_weight))
        if not score_inference or not answer.others or not answer.others[0].goal_probs:
            return
        hits = 0.0
        for other in answer.others:
            truth = self.combo[int(other.id.split("_")[1])]
            guess = max(other.goal_probs, key=other.goal_probs.__getitem__)
            hits += float(guess == truth)
        self._gi.append((self.t, hits, len(answer.others)))

    def gi_bins(self) -> tuple[list[float], list[int]]:
        """Hits and guesses per tenth of this episode's own length (bin ⌊10·t/T⌋, T its steps)."""
        hits, counts = [0.0] * TIME_BINS, [0] * TIME_BINS
        for t, h, n in self._gi:
            bin_ = min(TIME_BINS - 1, TIME_BINS * t // max(1, self.t))
            hits[bin_] += h
            counts[bin_] += n
        return hits, counts

    def advance(self, focal_action: int | None) -> None:
        actions = {}
        for agent in self.env.agents:
            if agent == FOCAL:
                actions[agent] = 0 if focal_action is None else focal_action
            else:
                actions[agent] = self.others[agent](self.env.task_observation(agent))
        _, rewards, _, _, infos = self.env.step(actions)
        for agent, r in rewards.items():
            self.rewards[agent] += float(r)
        for agent, info in infos.items():
            # The paper counts an episode completed "once its recipe has been finished or the
            # target location has been reached" (§4.1): particle's `reached` (ever in its area),
            # elsewhere the environment's `completed`.
            done = info.get("reached", info.get("completed", False))
            self.completed[agent] = self.completed[agent] or bool(done)
        self.t += 1

    def result(self, method: str, seed: int) -> EpisodeResult:
        others = [a for a in self.env.possible_agents if a != FOCAL]
        gi_hits, gi_counts = self.gi_bins()
        return EpisodeResult(
            method=method, seed=seed, combination=self.combo,
            focal_completed=self.completed[FOCAL],
            others_completed=float(np.mean([self.completed[a] for a in others])) if others else math.nan,
            focal_reward=self.rewards[FOCAL], team_reward=float(sum(self.rewards.values())),
            steps=self.t, gi_hits=gi_hits, gi_counts=gi_counts,
            mean_task_weight=float(np.mean(self._task_weights)) if self._task_weights else math.nan)


# -- aggregation and reports -------------------------------------------------------------------

def mean_ci(values: Sequence[float]) -> dict[str, float]:
    """Mean and the half-width of a 95% confidence interval (Student's t over the values)."""
    return stats.mean_ci(values).to_dict()


METRICS = ("focal_completed", "others_completed", "focal_reward", "team_reward")


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Per method: each metric's mean over each seed's episodes, then mean ± CI over seeds."""
    out: dict[str, Any] = {}
    for method in dict.fromkeys(r.method for r in results):
        mine = [r for r in results if r.method == method]
        seeds = sorted({r.seed for r in mine})
        entry: dict[str, Any] = {"episodes": len(mine), "seeds": len(seeds)}
        for metric in METRICS:
            per_seed = [float(np.nanmean([float(getattr(r, metric)) for r in mine if r.seed == s]))
                        for s in seeds]
            entry[metric] = mean_ci(per_seed)
        hits = np.sum([r.gi_hits for r in mine], axis=0)
        counts = np.sum([r.gi_counts for r in mine], axis=0)
        if counts.sum() > 0:
            entry["gi_accuracy_by_time"] = [float(h / c) if c else None
                                            for h, c in zip(hits, counts, strict=True)]
        out[method] = entry
    return out


def write_report(out_dir: Path, scenario: Scenario, results: Sequence[EpisodeResult], *,
                 title: str | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """JSON (every episode and the summary), PNG figures, and a Markdown report embedding them."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    payload = {"scenario": asdict(scenario), "summary": summary, **(extra or {}),
               "episodes": [asdict(r) for r in results]}
    (out_dir / "results.json").write_text(json.dumps(payload, indent=1, default=str) + "\n")
    figures = _figures(out_dir, summary)
    title = title or f"{scenario.env}, {scenario.n_agents} agents"
    lines = [f"# Evaluation: {title}", "",
             f"{len(scenario.combinations)} goal combination(s); methods: {', '.join(summary)}.", "",
             "| method | focal completion | others' completion | focal reward | team reward | episodes |",
             "|---|---|---|---|---|---|"]
    for method, s in summary.items():
        cells = [_fmt(s[m]) for m in METRICS]
        lines.append(f"| {method} | {' | '.join(cells)} | {s['episodes']} ({s['seeds']} seeds) |")
    lines += ["", "Means over evaluation seeds ± the half-width of a 95% confidence interval.", ""]
    lines += [f"![{name}]({name}.png)" for name in figures]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    return summary


def _fmt(stat: dict[str, float]) -> str:
    if math.isnan(stat["mean"]):
        return "–"
    ci = "" if math.isnan(stat["ci95"]) else f" ± {stat['ci95']:.2f}"
    return f"{stat['mean']:.2f}{ci}"


def _figures(out_dir: Path, summary: dict[str, Any]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    methods = list(summary)
    for metric_pair, name, ylabel in [
        (("focal_completed", "others_completed"), "completion", "completion rate"),
        (("focal_reward", "team_reward"), "reward", "episode reward"),
    ]:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        width = 0.38
        xs = np.arange(len(methods))
        for k, metric in enumerate(metric_pair):
            means = [summary[m][metric]["mean"] for m in methods]
            errs = [0.0 if math.isnan(summary[m][metric]["ci95"]) else summary[m][metric]["ci95"]
                    for m in methods]
            ax.bar(xs + (k - 0.5) * width, means, width, yerr=errs, capsize=3,
                   label=metric.replace("_", " "))
        ax.set_xticks(xs, methods)
        ax.set_ylabel(ylabel)
        ax.legend(frameon=False)
        fig.tight_layout()
        fig.savefig(out_dir / f"{name}.png", dpi=110)
        plt.close(fig)
        names.append(name)
    curves = {m: s["gi_accuracy_by_time"] for m, s in summary.items() if "gi_accuracy_by_time" in s}
    if curves:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        centres = (np.arange(TIME_BINS) + 0.5) / TIME_BINS
        for m, ys in curves.items():
            ax.plot(centres, [np.nan if y is None else y for y in ys], marker="o", label=m)
        ax.set_xlabel("normalised episode time")
        ax.set_ylabel("goal-inference accuracy")
        ax.set_ylim(0, 1)
        ax.legend(frameon=False)
        fig.tight_layout()
        fig.savefig(out_dir / "gi_accuracy.png", dpi=110)
        plt.close(fig)
        names.append("gi_accuracy")
    return names


def timed_evaluate(*args: Any, **kwargs: Any) -> tuple[list[EpisodeResult], float]:
    """:func:`evaluate` and its wall time in seconds."""
    t0 = time.perf_counter()
    results = evaluate(*args, **kwargs)
    return results, time.perf_counter() - t0
