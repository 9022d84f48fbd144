"""Training curves: the compact form kept in a version's metadata, and the PNG drawn from it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

MAX_POINTS = 200
"""Per-episode series longer than this are averaged over consecutive chunks."""


def _clean(value: float) -> float | None:
    """JSON has no NaN: a missing figure is null."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)


def downsample(values: Sequence[float], points: int = MAX_POINTS) -> tuple[list[int], list[float]]:
    """(episode index at the end of each chunk, chunk mean); at most ``points`` chunks."""
    n = len(values)
    if n == 0:
        return [], []
    chunk = max(1, math.ceil(n / points))
    xs, ys = [], []
    for start in range(0, n, chunk):
        part = values[start:start + chunk]
        xs.append(start + len(part))
        ys.append(round(sum(float(v) for v in part) / len(part), 5))
    return xs, ys


def ppo_curves(episode_returns: Sequence[float], episode_completed: Sequence[bool],
               updates: Sequence[dict[str, float]]) -> dict[str, Any]:
    """What a PPO job keeps: returns and completion per episode (downsampled), stats per update."""
    ep_x, ep_return = downsample(episode_returns)
    _, ep_completed = downsample([float(c) for c in episode_completed])
    keys = ("env_steps", "episodes", "mean_return", "completion_rate", "entropy_coef", "pg_loss", "v_loss",
            "entropy", "approx_kl", "clip_fraction")
    return {
        "episode": ep_x,
        "episode_return": ep_return,
        "episode_completion": ep_completed,
        "updates": {k: [_clean(u.get(k, float("nan"))) for u in updates] for k in keys},
    }


def draw(curves: dict[str, Any], title: str, path: Path) -> Path | None:
    """Draw the curves as a PNG (matplotlib, Agg); None when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    if "accuracy_by_time" in curves:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        acc = curves["accuracy_by_time"]
        axes[0].plot([(i + 0.5) / len(acc) for i in range(len(acc))],
                     [a if a is not None else float("nan") for a in acc], marker="o")
        axes[0].axhline(curves.get("chance", 0.0), linestyle="--", color="grey", label="chance")
        axes[0].set(xlabel="normalised episode time", ylabel="accuracy", ylim=(0, 1.05))
        axes[0].legend()
        axes[1].plot(range(1, len(curves["loss"]) + 1), curves["loss"])
        axes[1].set(xlabel="epoch", ylabel="cross-entropy")
    else:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        axes[0].plot(curves["episode"], curves["episode_return"])
        axes[0].set(xlabel="episodes", ylabel="return")
        axes[1].plot(curves["episode"], curves["episode_completion"])
        axes[1].set(xlabel="episodes", ylabel="completion", ylim=(-0.05, 1.05))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
