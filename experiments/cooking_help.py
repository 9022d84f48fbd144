"""Why does blending help the other cook so little? (#22's cooking-help question)

In the paper's cooking evaluation a cook that delivers leaves the kitchen, so the focal agent
(left room) can help only before its own dish is done; each right-room partner needs one
ingredient that only the left room reaches. This plays the zoo's cooking policies (one training
seed) in the paper's 2-agent interaction scenario twice — as the paper's protocol has it (the
finished focal agent leaves) and with ``stay_after_delivery`` (it stays and keeps acting, paid
nothing more) — for entropy blending, equal weighting and the task policy alone, and tests the
differences in the others' completion with Welch's t-test (scipy).

Run: ``python -m experiments.cooking_help [--episodes 100] [--zoo zoo]`` (writes
``docs/figures/cooking-help.json``): the zoo's one training seed, tests over episodes.

With ``--training-seeds 0 1 … --database-url URL --artifact-root DIR`` it plays the policies of a
store (e.g. one with the zoo and ``trainer/progress/cooking`` imported) under
the paper's protocol instead (``trainer.evaluate.evaluate_training_seeds``: each seed's focal
policies beside the next seed's task policies), and tests over per-training-seed means, as
``coexist results`` does.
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
from trainer.config import SEED_ALIAS
from trainer.evaluate import (
    EpisodeResult,
    Scenario,
    alias_training_seeds,
    evaluate,
    evaluate_training_seeds,
    trained_world,
)
from trainer.results import SCENARIOS, per_seed_means
from trainer.runner import code_revision

METHODS = ("entropy", "equal", "task")
VARIANTS = {"leaves": {}, "stays": {"stay_after_delivery": True}}


COLUMNS = ("focal_completed", "others_completed", "team_reward", "focal_reward", "steps",
           "mean_task_weight")


def _columns(results: list[EpisodeResult], seeds: list[int] | None) -> dict[str, dict[str, list[float]]]:
    """Method → metric → its values per episode, or with ``seeds``, its mean per training seed
    (``trainer.results.per_seed_means``, what ``coexist results`` tests on)."""
    by_method = {m: [r for r in results if r.method == m] for m in METHODS}
    if seeds is not None:
        return {m: per_seed_means(found, seeds)["per_seed"] for m, found in by_method.items()}
    return {m: {metric: [float(getattr(r, metric)) for r in found] for metric in COLUMNS}
            for m, found in by_method.items()}


def play(store: PolicyStore, episodes: int, *, seed: int = 0,
         training_seeds: list[int] | None = None) -> tuple[dict[str, list[EpisodeResult]], dict[str, float]]:
    """Each variant's episodes of every method, and its wall time: the policies at ``production``
    on evaluation seed ``seed``, or with two or more ``training_seeds``, the paper's protocol
    over them (each result's ``seed`` is then its training seed)."""
    spec = SCENARIOS["cooking-2"]
    played: dict[str, list[EpisodeResult]] = {}
    walls: dict[str, float] = {}
    for name, extra in VARIANTS.items():
        base = Scenario("cooking", 2, spec.combinations, dict(spec.env_options) | extra)
        t0 = time.perf_counter()
        if training_seeds:
            scenario = trained_world(store, base, SEED_ALIAS.format(training_seeds[0]))
            played[name] = evaluate_training_seeds(store, scenario, training_seeds, methods=METHODS,
                                                   setups=episodes, batch=episodes)
        else:
            scenario = trained_world(store, base)
            played[name] = evaluate(store, scenario, methods=METHODS, episodes=episodes,
                                    seeds=(seed,), batch=episodes)
        walls[name] = round(time.perf_counter() - t0, 1)
    return played, walls


def figures(played: dict[str, list[EpisodeResult]], walls: dict[str, float], *, episodes: int,
            policies: str, seed: int = 0, training_seeds: list[int] | None = None) -> dict[str, Any]:
    """The figures file: per variant and method the metrics' means with 95% intervals, and the
    Welch tests, over episodes or, with ``training_seeds``, over per-training-seed means."""
    spec = SCENARIOS["cooking-2"]
    unit = training_seeds or None
    out: dict[str, Any] = {
        "question": "does the focal agent's leaving after its delivery keep blending from helping?",
        "scenario": "cooking-2", "combinations": [list(c) for c in spec.combinations],
        "episodes_per_combination": episodes,
        **({"training_seeds": training_seeds, "partners": "the task policies of the next training seed",
            "tests_over": "per-training-seed means"} if training_seeds else
           {"evaluation_seed": seed, "training_seeds": 1, "tests_over": "episodes"}),
        "policies": policies, "commit": code_revision(),
        "when": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "wall_time_s": walls,
        "episodes": {name: len(results) for name, results in played.items()},
        "metrics": {}, "tests": {}}
    columns = {name: _columns(results, unit) for name, results in played.items()}
    for name, by_method in columns.items():
        for method in METHODS:
            out["metrics"][f"{name}/{method}"] = {
                metric: stats.mean_ci(by_method[method][metric]).to_dict() for metric in COLUMNS}
    for method in METHODS:  # staying against leaving, per method
        for metric in ("others_completed", "focal_completed", "team_reward"):
            test = stats.welch(columns["stays"][method][metric], columns["leaves"][method][metric])
            out["tests"][f"{method}: stays − leaves, {metric}"] = test.to_dict()
    for name in VARIANTS:  # blending against the task policy alone and against equal weights
        for other in ("task", "equal"):
            for metric in ("others_completed", "focal_completed", "team_reward"):
                test = stats.welch(columns[name]["entropy"][metric], columns[name][other][metric])
                out["tests"][f"{name}: entropy − {other}, {metric}"] = test.to_dict()
    # How much of a step the task policy keeps under entropy blending (w_t), per variant, over episodes.
    out["mean_task_weight"] = {
        name: float(np.nanmean([r.mean_task_weight for r in played[name] if r.method == "entropy"]))
        for name in VARIANTS}
    return out


def run(zoo: Path, episodes: int, seed: int) -> dict[str, Any]:
    """The zoo's policies (one training seed), both variants, every method: the figures file."""
    with tempfile.TemporaryDirectory() as tmp:
        store = PolicyStore.open(f"sqlite:///{tmp}/zoo.sqlite", f"{tmp}/artifacts", check_schema=False)
        store.upgrade()
        import_zoo(store, zoo, actor="cooking-help")
        try:
            played, walls = play(store, episodes, seed=seed)
        finally:
            store.close()
    return figures(played, walls, episodes=episodes, policies=str(zoo), seed=seed)


def run_training_seeds(store: PolicyStore, episodes: int, training_seeds: list[int]) -> dict[str, Any]:
    """The store's policies of ``training_seeds`` (two or more) under the paper's protocol. Like
    ``coexist results --plan cooking``, it first points each policy's ``seed-<s>`` alias at the
    cooking plan's newest version of seed *s* (``alias_training_seeds``)."""
    if len(training_seeds) < 2:
        raise ValueError("--training-seeds needs two or more seeds (each seed's partners are the next's)")
    found = alias_training_seeds(store, "cooking", plan="cooking")
    missing = sorted(set(training_seeds) - set(found))
    if missing:
        raise ValueError(f"the store has no cooking policies trained with seed(s) {missing}")
    played, walls = play(store, episodes, training_seeds=training_seeds)
    return figures(played, walls, episodes=episodes, policies=store.url,
                   training_seeds=training_seeds)


def main(argv: list[str] | None = None) -> None:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--zoo", type=Path, default=Path("zoo"))
    parser.add_argument("--episodes", type=int, default=100, help="Episodes per combination.")
    parser.add_argument("--seed", type=int, default=0, help="The evaluation seed (the zoo's run).")
    parser.add_argument("--training-seeds", type=int, nargs="+", default=None,
                        help="Play these training seeds of the store at --database-url instead "
                             "of the zoo (the paper's protocol; two or more).")
    parser.add_argument("--database-url", default=None)
    parser.add_argument("--artifact-root", default=None)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/cooking-help.json"))
    args = parser.parse_args(argv)
    if args.training_seeds is not None and (args.database_url is None or len(args.training_seeds) < 2):
        parser.error("--training-seeds needs two or more seeds and --database-url")
    torch.set_num_threads(1)
    if args.training_seeds is None:
        result = run(args.zoo, args.episodes, args.seed)
    else:
        store = PolicyStore.open(args.database_url, args.artifact_root)
        try:
            result = run_training_seeds(store, args.episodes, args.training_seeds)
        except ValueError as exc:
            parser.error(str(exc))
        finally:
            store.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for key, test in result["tests"].items():
        print(f"{key}: diff {test['diff']:+.3f}, p {test['p']:.3g}")
    print(f"figures in {args.out}")


if __name__ == "__main__":
    main()
