"""Can a foraging task learner, alone, beat a random agent? By the rule that draws food levels.

The paper trains each foraging task policy alone (1000 episodes) and its blending rests on those
policies. This measures, for every training seed whose ``foraging/task/collect_food`` version the
store holds (aliased ``seed-<s>`` by ``trainer.evaluate.alias_training_seeds``), the policy
acting alone (actions sampled from it, as the service would) against a uniformly random agent on
the same fields, in the world the policy was trained in (its ``metadata.env_options``; n_agents
1): the episode return (food loaded less the step penalty), how often the field is cleared, the
steps taken, and a Welch t-test over training seeds (``trainer.stats.welch``) of the policy's
per-seed means against the random agent's; and, from the version's ``curves.episode_return``, the
training return of its first and last tenth of episodes (Fig. 5's measure), Welch over seeds.

Run it once per store, each store trained by one food-level rule (``docs/env-foraging.md``,
``food_levels``); each run adds its rule's entry to the figures file:

    python -m experiments.foraging_food_levels --database-url URL --artifact-root DIR \\
        --label fixed --episodes 100 --out docs/figures/foraging-food-levels.json
    python -m experiments.foraging_food_levels --render docs/figures/foraging-food-levels.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork, sample_action
from policy_store.store import PolicyStore
from policy_store.worlds import version_world
from trainer.envs.foraging import ACTIONS, ForagingEnv
from trainer.evaluate import SEED_ALIAS, alias_training_seeds
from trainer.runner import code_revision
from trainer.stats import mean_ci, welch

EVAL_SEED = 20_261_222
"""Training seed *s* plays episode seeds ``EVAL_SEED + 1000·s + e``; the random agent the same."""
METRICS = ("return", "completed", "steps")
TASK = "foraging/task/collect_food"


def play(policy: FastNetwork | None, options: dict[str, Any], episodes: int,
         seed: int) -> dict[str, list[float]]:
    """``episodes`` alone with ``policy`` (None: uniformly random actions), per-episode metrics."""
    env = ForagingEnv(**{**options, "n_agents": 1})
    rng = np.random.default_rng([seed, 7])
    out: dict[str, list[float]] = {m: [] for m in METRICS}
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        total, done, steps, cleared = 0.0, False, 0, False
        while not done:
            view = obs["agent_0"]
            if policy is None:
                action = int(rng.integers(len(ACTIONS)))
            else:
                action, _ = sample_action(policy.logits(view), rng)
            obs, reward, terminated, truncated, _ = env.step({"agent_0": action})
            total += reward["agent_0"]
            steps += 1
            cleared = terminated["agent_0"]
            done = cleared or truncated["agent_0"]
        out["return"].append(total)
        out["completed"].append(float(cleared))
        out["steps"].append(float(steps))
    return out


def clearable(options: dict[str, Any], fields: int = 1000) -> dict[str, float]:
    """Per team size 1–5: the share of ``fields`` reset fields (seeds 0 …) whose every food the
    whole team could load together (its level at most the agents' summed level)."""
    out = {}
    for n in range(1, 6):
        env = ForagingEnv(**{**options, "n_agents": n})
        ok = 0
        for seed in range(fields):
            env.reset(seed=seed)
            lbf = env.lbf
            ok += int(lbf.field.max() <= sum(int(p.level) for p in lbf.players))
        out[str(n)] = ok / fields
    return out


def measure(store: PolicyStore, episodes: int, plan: str | None) -> dict[str, Any]:
    """Per training seed: the task policy's and the random agent's per-episode means, and the tests."""
    seeds = alias_training_seeds(store, "foraging", plan=plan)
    if not seeds:
        raise SystemExit(f"the store holds no {TASK} version aliased by training seed")
    per_seed: dict[str, dict[str, Any]] = {}
    options: dict[str, Any] | None = None
    t0 = time.perf_counter()
    for s in seeds:
        loaded = store.load(f"{TASK}:{SEED_ALIAS.format(s)}")
        trained = version_world(loaded.version)
        if options is not None and trained != options:
            raise SystemExit(f"seed {s} was trained in another world: {trained} against {options}")
        options = trained
        policy = FastNetwork(parse_spec(loaded.version.spec), loaded.tensors)
        base = EVAL_SEED + 1000 * s
        returns = np.asarray(loaded.version.metadata.get("curves", {}).get("episode_return", []))
        tenth = max(1, len(returns) // 10)
        per_seed[str(s)] = {"version": str(loaded.version.ref),
                            "policy": _means(play(policy, trained, episodes, base)),
                            "random": _means(play(None, trained, episodes, base)),
                            "training": {"first_tenth": float(returns[:tenth].mean()),
                                         "last_tenth": float(returns[-tenth:].mean())}}
    summary: dict[str, Any] = {}
    for metric in METRICS:
        a = [per_seed[str(s)]["policy"][metric] for s in seeds]
        b = [per_seed[str(s)]["random"][metric] for s in seeds]
        summary[metric] = {"policy": mean_ci(a).to_dict(), "random": mean_ci(b).to_dict(),
                           "welch": welch(a, b).to_dict()}
    first = [per_seed[str(s)]["training"]["first_tenth"] for s in seeds]
    last = [per_seed[str(s)]["training"]["last_tenth"] for s in seeds]
    summary["training_return"] = {"last_tenth": mean_ci(last).to_dict(),
                                  "first_tenth": mean_ci(first).to_dict(),
                                  "welch": welch(last, first).to_dict()}
    return {"training_seeds": seeds, "episodes_per_seed": episodes, "env_options": options or {},
            "clearable_fields": clearable(options or {}),
            "plan": plan, "wall_time_s": round(time.perf_counter() - t0, 1), "per_seed": per_seed,
            "summary": summary}


def _means(values: dict[str, list[float]]) -> dict[str, float]:
    return {k: float(np.mean(v)) for k, v in values.items()}


def render(figures: dict[str, Any]) -> str:
    """A Markdown table per label: policy against random, per metric, over training seeds."""
    lines = ["| food levels | metric | task policy alone | random agent | policy − random | p (Welch) "
             "| seeds × episodes |", "|---|---|---|---|---|---|---|"]
    for label, entry in figures["labels"].items():
        for metric in METRICS:
            row = entry["summary"][metric]
            p, r, test = row["policy"], row["random"], row["welch"]
            lines.append(f"| {label} | {metric} | {p['mean']:.3f} ± {p['ci95']:.3f} | "
                         f"{r['mean']:.3f} ± {r['ci95']:.3f} | {test['diff']:+.3f} | "
                         f"{test['p']:.2g} | {len(entry['training_seeds'])} × {entry['episodes_per_seed']} |")
    lines += ["", "| food levels | fields the team can clear, 1 agent | 2 | 3 | 4 | 5 |",
              "|---|---|---|---|---|---|"]
    for label, entry in figures["labels"].items():
        share = entry["clearable_fields"]
        lines.append(f"| {label} | " + " | ".join(f"{share[str(n)]:.1%}" for n in range(1, 6)) + " |")
    lines += ["", "| food levels | training return, last tenth | first tenth | last − first | p (Welch) "
              "| seeds |", "|---|---|---|---|---|---|"]
    for label, entry in figures["labels"].items():
        row = entry["summary"]["training_return"]
        last, first, test = row["last_tenth"], row["first_tenth"], row["welch"]
        lines.append(f"| {label} | {last['mean']:.3f} ± {last['ci95']:.3f} | {first['mean']:.3f} ± "
                     f"{first['ci95']:.3f} | {test['diff']:+.3f} | {test['p']:.2g} | "
                     f"{len(entry['training_seeds'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--database-url")
    parser.add_argument("--artifact-root")
    parser.add_argument("--label", help="the entry's name in the figures file, e.g. the food_levels rule")
    parser.add_argument("--plan", help="only versions this plan trained count")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/foraging-food-levels.json"))
    parser.add_argument("--render", type=Path, help="print the tables of this figures file and stop")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(args.render.read_text())))
        return 0
    if not (args.database_url and args.artifact_root and args.label):
        parser.error("--database-url, --artifact-root and --label are needed to measure")
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    store = PolicyStore.open(args.database_url, args.artifact_root)
    try:
        entry = measure(store, args.episodes, args.plan)
    finally:
        store.close()
    figures = json.loads(args.out.read_text()) if args.out.exists() else {"labels": {}}
    entry.update(when=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), commit=code_revision())
    figures["labels"][args.label] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n")
    print(render(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
