"""Why does blending help the other cook so little? (#22's cooking-help question)

In the paper's cooking evaluation a cook that delivers leaves the kitchen, so the focal agent
(left room) can help only before its own dish is done; each right-room partner needs one
ingredient that only the left room reaches. This plays the zoo's cooking policies (one training
seed) in the paper's 2-agent interaction scenario twice — as the paper's protocol has it (the
finished focal agent leaves) and with ``stay_after_delivery`` (it stays and keeps acting, paid
nothing more) — for entropy blending, equal weighting and the task policy alone, and tests the
differences in the others' completion with Welch's t-test over episodes (scipy).

Run: ``python -m experiments.cooking_help [--episodes 100] [--zoo zoo]`` (writes
``docs/figures/cooking-help.json``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo
from trainer import stats
from trainer.evaluate import EpisodeResult, Scenario, evaluate, trained_world
from trainer.results import SCENARIOS
from trainer.runner import code_revision

METHODS = ("entropy", "equal", "task")
VARIANTS = {"leaves": {}, "stays": {"stay_after_delivery": True}}


def _column(results: list[EpisodeResult], method: str, metric: str) -> list[float]:
    return [float(getattr(r, metric)) for r in results if r.method == method]


def run(zoo: Path, episodes: int, seed: int) -> dict[str, Any]:
    """Both variants, every method; per-episode columns and the tests."""
    spec = SCENARIOS["cooking-2"]
    played: dict[str, list[EpisodeResult]] = {}
    walls: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = PolicyStore.open(f"sqlite:///{tmp}/zoo.sqlite", f"{tmp}/artifacts", check_schema=False)
        store.upgrade()
        import_zoo(store, zoo, actor="cooking-help")
        try:
            for name, extra in VARIANTS.items():
                base = Scenario("cooking", 2, spec.combinations, dict(spec.env_options) | extra)
                scenario = trained_world(store, base)
                t0 = time.perf_counter()
                played[name] = evaluate(store, scenario, methods=METHODS, episodes=episodes,
                                        seeds=(seed,), batch=episodes)
                walls[name] = round(time.perf_counter() - t0, 1)
        finally:
            store.close()
    out: dict[str, Any] = {
        "question": "does the focal agent's leaving after its delivery keep blending from helping?",
        "scenario": "cooking-2", "combinations": [list(c) for c in spec.combinations],
        "episodes_per_combination": episodes, "evaluation_seed": seed, "training_seeds": 1,
        "policies": str(zoo), "commit": code_revision(),
        "when": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "wall_time_s": walls,
        "metrics": {}, "tests": {}}
    for name, results in played.items():
        for method in METHODS:
            out["metrics"][f"{name}/{method}"] = {
                metric: stats.mean_ci(_column(results, method, metric)).to_dict()
                for metric in ("focal_completed", "others_completed", "team_reward", "focal_reward",
                               "steps", "mean_task_weight")}
    for method in METHODS:  # staying against leaving, per method
        for metric in ("others_completed", "focal_completed", "team_reward"):
            test = stats.welch(_column(played["stays"], method, metric),
                               _column(played["leaves"], method, metric))
            out["tests"][f"{method}: stays − leaves, {metric}"] = test.to_dict()
    for name in VARIANTS:  # blending against the task policy alone and against equal weights
        for other in ("task", "equal"):
            for metric in ("others_completed", "focal_completed", "team_reward"):
                test = stats.welch(_column(played[name], "entropy", metric),
                                   _column(played[name], other, metric))
                out["tests"][f"{name}: entropy − {other}, {metric}"] = test.to_dict()
    # How much of a step the task policy keeps under entropy blending (w_t), per variant.
    out["mean_task_weight"] = {name: float(np.nanmean(_column(played[name], "entropy", "mean_task_weight")))
                               for name in VARIANTS}
    return out


def main(argv: list[str] | None = None) -> None:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--zoo", type=Path, default=Path("zoo"))
    parser.add_argument("--episodes", type=int, default=100, help="Episodes per combination.")
    parser.add_argument("--seed", type=int, default=0, help="The evaluation seed.")
    parser.add_argument("--out", type=Path, default=Path("docs/figures/cooking-help.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    figures = run(args.zoo, args.episodes, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n")
    for key, test in figures["tests"].items():
        print(f"{key}: diff {test['diff']:+.3f}, p {test['p']:.3g}")
    print(f"figures in {args.out}")


if __name__ == "__main__":
    main()
