"""The figures of the training sittings' report, drawn from ``experiments.evaluate_training``'s JSON.

The report is ``docs/reports/2026-12-training-sittings.md``; the figures:

- ``gi_accuracy.png``: goal-inference accuracy by tenth of normalised episode time, per environment,
  against chance (the paper's Fig. 9).
- ``scaling.png``: the training wall time blending needs as the number of goals grows (one task and
  one interaction policy per goal, plus the GI model), against what a joint learner needs to cover
  every goal combination of a team (one run per combination), from measured job times.

Run: ``python -m experiments.report_figures --eval ENV=JSON ... --scaling JSON --out docs/figures``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def blending_cost_by_goals(evaluation: dict[str, Any]) -> list[tuple[int, float]]:
    """(goals, seconds): the GI model plus each goal's task and interaction jobs, goal by goal in
    plan order — the wall time of a one-worker plan over the first G goals."""
    cost = evaluation["cost"]
    gi = sum(float(c["wall_time_s"] or 0.0) for j, c in cost.items() if j.startswith("goal_inference/"))
    total = gi
    points: list[tuple[int, float]] = []
    for goal in evaluation["task"]:
        total += sum(float(c["wall_time_s"] or 0.0) for j, c in cost.items()
                     if j.split("/")[0] in ("task", "interaction") and j.split("/")[1] == goal)
        points.append((len(points) + 1, total))
    return points


def joint_cost_by_team(evaluation: dict[str, Any]) -> dict[int, float]:
    """Team size → seconds of one joint run (one combination)."""
    return {len(goal.split("+")): float(j["wall_time_s"]) for goal, j in evaluation["joint"].items()}


def draw(evals: dict[str, dict[str, Any]], scaling: dict[str, Any] | None, out_dir: Path) -> list[Path]:
    """Write the report's PNGs into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=90)
    for env, evaluation in evals.items():
        gi = evaluation.get("goal_inference") or {}
        acc = gi.get("accuracy_by_time")
        if not acc or (gi.get("chance") or 1.0) >= 1.0:  # one goal (foraging): nothing to infer
            continue
        xs = [(i + 0.5) / len(acc) for i in range(len(acc))]
        line = ax.plot(xs, [a if a is not None else float("nan") for a in acc], marker="o", label=env)[0]
        ax.axhline(gi["chance"], color=line.get_color(), linestyle=":", linewidth=1)
    ax.set_xlabel("normalised episode time")
    ax.set_ylabel("GI accuracy (dotted: chance)")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8)
    written.append(_save(fig, out_dir / "gi_accuracy.png"))

    if scaling is not None and "particle" in evals:
        points = blending_cost_by_goals(evals["particle"])
        joint = joint_cost_by_team(scaling)
        fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=90)
        goals = [g for g, _ in points]
        ax.plot(goals, [s / 60 for _, s in points], marker=".", label="blending: task + interaction per goal")
        for team in sorted(joint):
            ax.plot(goals, [joint[team] * g**team / 60 for g in goals], linestyle="--",
                    label=f"joint learner, team of {team}: G^{team} runs")
        ax.set_yscale("log")
        ax.set_xlabel("goals G")
        ax.set_ylabel("training wall time (min, one worker)")
        ax.legend(fontsize=7)
        written.append(_save(fig, out_dir / "scaling.png"))
    return written


def _save(fig: Any, path: Path) -> Path:
    """Lay out, write and close ``fig``; its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    """Draw the report's figures from evaluation JSON files."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--eval", action="append", default=[], metavar="ENV=JSON")
    parser.add_argument("--scaling", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    evals = {}
    for item in args.eval:
        env, _, path = item.partition("=")
        evals[env] = json.loads(Path(path).read_text())
    scaling = json.loads(args.scaling.read_text()) if args.scaling else None
    for path in draw(evals, scaling, args.out):
        print(f"wrote {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
