"""Does GPL learn? Its training seeds against a random learner and the task policy, by team size.

For every training seed *s* whose GPL version the store holds at alias ``seed-<s>``
(``trainer.evaluate.alias_training_seeds``), with seed *s*'s collect_food task policy as the
teammates (what it trained beside):

- **the learning curve**: the greedy return the run recorded every ``eval_every`` env steps
  (``curves.greedy``), beside its training return and ε;
- **fixed teams of 1–5 agents** (nobody entering or leaving) on the paper's foraging (8×8, 400
  steps): the mean over ``--episodes`` episodes of the learner's own reward (what it trained on,
  less its step penalty) and of the team's food, for GPL acting greedily, a uniformly random
  learner and the task policy acting for the learner (sampled), on the same episode seeds;
- **open teams** as in training (2–5 present, turned over by timers);
- **per team size, Welch t-tests over the training seeds** of GPL's per-seed means against the
  random learner's and the task policy's (``trainer.stats.welch``).

Writes a JSON figures file; ``docs/reports/2026-12-21-gpl.md`` is its reading.

Run: ``python -m experiments.gpl_report --database-url URL --artifact-root DIR --episodes 48
--out docs/figures/gpl-learning.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.errors import StoreError
from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from policy_store.store import PolicyStore
from policy_store.worlds import version_world
from trainer.evaluate import SEED_ALIAS
from trainer.gpl import GPLConfig, load_network, open_episodes
from trainer.stats import mean_ci, welch

LEARNERS = ("gpl", "random", "task")
TEAM_SIZES = (1, 2, 3, 4, 5)
EVAL_SEED = 20_261_221
"""The episodes' seed: every learner and training seed plays the same fields."""


def _seeds(store: PolicyStore) -> list[int]:
    found = []
    for s in range(100):
        try:
            store.resolve("foraging/gpl/collect_food", SEED_ALIAS.format(s))
        except StoreError:  # a seed without a GPL version is simply absent
            continue
        found.append(s)
    return found


def _play(network: Any, task: FastNetwork, config: GPLConfig, learner: str, episodes: int,
          agents: int | None, joint: FastNetwork | None = None, *,
          options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Mean learner's reward and team food over the episodes (same seeds for every learner), and
    the team's food per episode, in the world ``options`` (GPL's training env options)."""
    kwargs: dict[str, Any] = {"env_options": dict(options or {}), "episodes": episodes, "seed": EVAL_SEED,
                              "agents": agents}
    net = network if learner == "gpl" else None
    baseline = "task" if learner == "task" else "random"
    own, team = open_episodes(net, task, config, baseline=baseline,
                              learner_policy=joint if learner == "joint" else None, **kwargs)
    return {"own": float(np.mean(own)), "team": float(np.mean(team)), "team_per_episode": team}


def _joint_learner(store: PolicyStore, seed: int, agents: int) -> FastNetwork | None:
    """The seed's joint learner for ``agents`` collect_food agents, if the store has one."""
    name = "foraging/joint/" + "+".join(["collect_food"] * agents)
    try:
        loaded = store.load(f"{name}:{SEED_ALIAS.format(seed)}")
    except StoreError:
        return None
    return FastNetwork(parse_spec(loaded.version.spec), loaded.tensors)


def measure(store: PolicyStore, episodes: int, reuse: dict[str, Any] | None = None) -> dict[str, Any]:
    """The figures of every seed with a GPL version; ``reuse``: an earlier figures file whose
    per-seed rows are kept for the same versions measured the same way (only new seeds are played)."""
    seeds = _seeds(store)
    if len(seeds) < 2:
        raise SystemExit(f"GPL versions for {len(seeds)} training seed(s): the tests need two or more")
    per_seed: dict[int, dict[str, Any]] = {}
    kept = {}
    if reuse and reuse.get("episodes_per_learner") == episodes and reuse.get("episode_seed") == EVAL_SEED:
        kept = reuse.get("per_seed", {})
    for s in seeds:
        ref = str(store.resolve("foraging/gpl/collect_food", SEED_ALIAS.format(s)).ref)
        if kept.get(str(s), {}).get("version") == ref:
            per_seed[s] = kept[str(s)]
            print(f"seed {s}: kept from the earlier figures", flush=True)
            continue
        t0 = time.perf_counter()
        gpl = store.load(f"foraging/gpl/collect_food:{SEED_ALIAS.format(s)}")
        task_loaded = store.load(f"foraging/task/collect_food:{SEED_ALIAS.format(s)}")
        task = FastNetwork(parse_spec(task_loaded.version.spec), task_loaded.tensors)
        network = load_network(gpl.version.spec, gpl.tensors)
        meta = gpl.version.metadata
        config = GPLConfig.from_dict(meta["hyperparameters"])
        world = version_world(gpl.version)
        row: dict[str, Any] = {"version": str(gpl.version.ref), "teammates": str(task_loaded.version.ref),
                               "env_options": world,
                               "training_cost": meta.get("training_cost"),
                               "greedy_curve": meta.get("curves", {}).get("greedy"),
                               "summary": meta.get("summary"), "fixed": {}, "open": {}}
        for n in TEAM_SIZES:
            row["fixed"][str(n)] = {learner: _play(network, task, config, learner, episodes, n, options=world)
                                    for learner in LEARNERS}
        joint = _joint_learner(store, s, 5)  # Fig. 10's scenario: GPL against the joint learner
        if joint is not None:
            five = row["fixed"]["5"]
            five["joint"] = _play(network, task, config, "joint", episodes, 5, joint, options=world)
            row["gpl_vs_joint_5_agents_over_episodes"] = welch(five["gpl"]["team_per_episode"],
                                                               five["joint"]["team_per_episode"]).to_dict()
        row["open"] = {learner: _play(network, task, config, learner, episodes, None, options=world)
                       for learner in LEARNERS}
        row["eval_wall_s"] = round(time.perf_counter() - t0, 1)
        per_seed[s] = row
        print(f"seed {s}: 5 agents {row['fixed']['5']}, {row['eval_wall_s']} s", flush=True)
    tests: dict[str, Any] = {}
    for team in [*map(str, TEAM_SIZES), "open"]:
        def values(learner: str, metric: str, team: str = team) -> list[float]:
            return [(per_seed[s]["open"] if team == "open" else per_seed[s]["fixed"][team])[learner][metric]
                    for s in seeds]

        tests[team] = {metric: {
            "means": {learner: mean_ci(values(learner, metric)).to_dict() for learner in LEARNERS},
            "gpl_vs_random": welch(values("gpl", metric), values("random", metric)).to_dict(),
            "gpl_vs_task": welch(values("gpl", metric), values("task", metric)).to_dict(),
        } for metric in ("own", "team")}
    return {"seeds": seeds, "episodes_per_learner": episodes, "episode_seed": EVAL_SEED,
            "per_seed": {str(s): r for s, r in per_seed.items()}, "tests": tests}


def render(figures: dict[str, Any]) -> str:
    """Markdown tables of a figures file: the greedy curves, and GPL against both baselines by team
    size (means over training seeds ± their 95% interval, Welch p over the seeds)."""
    seeds = figures["seeds"]
    lines = ["| training seed | version | env steps | episodes | updates | wall time (CPU-h) | training "
             "return, last 100 episodes | fields cleared, last 100 |", "|---|---|---|---|---|---|---|---|"]
    for s in seeds:
        row = figures["per_seed"][str(s)]
        cost, summary = row["training_cost"] or {}, row["summary"] or {}
        lines.append(f"| {s} | `{row['version']}` | {cost.get('env_steps', 0):,} | "
                     f"{cost.get('episodes', 0):,} | {cost.get('updates', 0):,} | "
                     f"{cost.get('wall_time_s', 0) / 3600:.2f} | "
                     f"{summary.get('final_mean_return', float('nan')):.2f} | "
                     f"{summary.get('final_completion_rate', float('nan')):.2f} |")
    lines += ["", "| env steps | " + " | ".join(f"seed {s}" for s in seeds) + " |",
             "|---|" + "---|" * len(seeds)]
    empty: dict[str, list[float]] = {"env_steps": [], "return": []}
    curves = {s: figures["per_seed"][str(s)]["greedy_curve"] or empty for s in seeds}
    steps = sorted({int(x) for c in curves.values() for x in c["env_steps"]})
    for x in steps[::2] + steps[-1:] * (len(steps) % 2 == 0):
        row = []
        for s in seeds:
            c = dict(zip((int(v) for v in curves[s]["env_steps"]), curves[s]["return"], strict=True))
            row.append(f"{c[x]:.2f}" if x in c else "–")
        lines.append(f"| {x:,} | " + " | ".join(row) + " |")
    lines += ["", "| agents | metric | GPL | random learner | task policy | GPL − random (p) "
              "| GPL − task (p) |", "|---|---|---|---|---|---|---|"]
    for team, by_metric in figures["tests"].items():
        for metric, t in by_metric.items():
            m = t["means"]

            def cell(learner: str, m: dict[str, Any] = m) -> str:
                return f"{m[learner]['mean']:.2f} ± {m[learner]['ci95']:.2f}"

            def test(key: str, t: dict[str, Any] = t) -> str:
                return f"{t[key]['diff']:+.2f} ({t[key]['p']:.2g})"

            label = "learner's reward" if metric == "own" else "team's food"
            lines.append(f"| {team} | {label} | {cell('gpl')} | {cell('random')} | {cell('task')} | "
                         f"{test('gpl_vs_random')} | {test('gpl_vs_task')} |")
    joint = [(s, figures["per_seed"][str(s)]) for s in seeds
             if "gpl_vs_joint_5_agents_over_episodes" in figures["per_seed"][str(s)]]
    if joint:
        lines += ["", "| training seed | GPL, team's food | joint learner, team's food | GPL − joint (p, "
                  "over episodes) |", "|---|---|---|---|"]
        for s, row in joint:
            five, t = row["fixed"]["5"], row["gpl_vs_joint_5_agents_over_episodes"]
            lines.append(f"| {s} | {five['gpl']['team']:.2f} | {five['joint']['team']:.2f} | "
                         f"{t['diff']:+.2f} ({t['p']:.2g}) |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--database-url")
    parser.add_argument("--artifact-root")
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--render", action="store_true",
                        help="Only print --out's figures as Markdown tables.")
    parser.add_argument("--reuse", action="store_true",
                        help="Keep --out's rows of seeds whose versions it already measured.")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(args.out.read_text())), end="")
        return 0
    if not args.database_url or not args.artifact_root:
        parser.error("measuring needs --database-url and --artifact-root")
    reuse = json.loads(args.out.read_text()) if args.reuse and args.out.exists() else None
    import torch

    torch.set_num_threads(1)
    store = PolicyStore.open(args.database_url, args.artifact_root)
    try:
        figures = measure(store, args.episodes, reuse)
    finally:
        store.close()
    figures["command"] = ("python -m experiments.gpl_report --database-url URL --artifact-root DIR "
                          f"--episodes {args.episodes} --out {args.out}" + (" --reuse" if args.reuse else ""))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
