"""Line charts drawn on the server: the geometry here, the SVG in templates/chart.html (no chart
library, nothing fetched by the browser)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")
WIDTH, HEIGHT = 420, 220
MARGIN_LEFT, MARGIN_RIGHT, MARGIN_TOP, MARGIN_BOTTOM = 56, 12, 26, 34


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _ticks(lo: float, hi: float) -> list[float]:
    """About five round tick values covering [lo, hi]."""
    span = hi - lo
    raw = span / 4
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def _label(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e4 or abs(value) < 1e-3:
        return f"{value:.1e}"
    return f"{value:.4g}"


@dataclass(frozen=True)
class Tick:
    at: float
    """Where it is drawn, in SVG coordinates (y for the y axis, x for the x axis)."""
    label: str


@dataclass(frozen=True)
class Series:
    name: str
    colour: str
    runs: tuple[tuple[tuple[float, float], ...], ...]
    """The points between gaps, in SVG coordinates: each run of more than one is a line; a
    run of 12 points or fewer also shows its points."""


@dataclass(frozen=True)
class Chart:
    """What templates/chart.html draws: a titled plot area, its ticks, optional reference line, series."""

    title: str
    empty: bool = False
    x_label: str = ""
    y_ticks: tuple[Tick, ...] = ()
    x_ticks: tuple[Tick, ...] = ()
    reference: Tick | None = None
    series: tuple[Series, ...] = ()
    width: int = WIDTH
    height: int = HEIGHT
    left: int = MARGIN_LEFT
    top: int = MARGIN_TOP
    right: int = WIDTH - MARGIN_RIGHT
    bottom: int = HEIGHT - MARGIN_BOTTOM
    plot_width: int = WIDTH - MARGIN_LEFT - MARGIN_RIGHT
    plot_height: int = HEIGHT - MARGIN_TOP - MARGIN_BOTTOM


def line_chart(title: str, xs: Sequence[float | None], series: Mapping[str, Sequence[float | None]], *,
               x_label: str = "", y_range: tuple[float, float] | None = None,
               reference: tuple[str, float] | None = None) -> Chart:
    """One chart of named series over shared ``xs``; None/NaN points are gaps.

    ``reference`` is a dashed horizontal line (e.g. chance level) with its label.
    """
    ys_all = [y for ys in series.values() for y in _finite(ys)]
    if reference is not None:
        ys_all.append(reference[1])
    xs_f = [float(i if x is None else x) for i, x in enumerate(xs)]
    if not ys_all or not xs_f:
        return Chart(title, empty=True)
    y_lo, y_hi = y_range if y_range is not None else (min(ys_all), max(ys_all))
    if y_hi - y_lo < 1e-12:
        pad = abs(y_hi) * 0.1 or 1.0
        y_lo, y_hi = y_lo - pad, y_hi + pad
    x_lo, x_hi = min(xs_f), max(xs_f)
    if x_hi - x_lo < 1e-12:
        x_lo, x_hi = x_lo - 1, x_hi + 1
    plot_w = WIDTH - MARGIN_LEFT - MARGIN_RIGHT
    plot_h = HEIGHT - MARGIN_TOP - MARGIN_BOTTOM

    def sx(x: float) -> float:
        return MARGIN_LEFT + (x - x_lo) / (x_hi - x_lo) * plot_w

    def sy(y: float) -> float:
        return MARGIN_TOP + (1 - (y - y_lo) / (y_hi - y_lo)) * plot_h

    drawn = []
    for k, (name, ys) in enumerate(series.items()):
        runs: list[list[tuple[float, float]]] = [[]]
        for x, value in zip(xs_f, ys, strict=False):
            if value is None or not math.isfinite(float(value)):
                runs.append([])
            else:
                runs[-1].append((sx(x), sy(float(value))))
        drawn.append(Series(name, PALETTE[k % len(PALETTE)], tuple(tuple(run) for run in runs)))
    return Chart(title, x_label=x_label,
                 y_ticks=tuple(Tick(sy(t), _label(t)) for t in _ticks(y_lo, y_hi)),
                 x_ticks=tuple(Tick(sx(t), _label(t)) for t in _ticks(x_lo, x_hi)),
                 reference=None if reference is None else Tick(sy(reference[1]), reference[0]),
                 series=tuple(drawn))


def training_charts(curves: dict[str, object]) -> list[Chart]:
    """The charts of a version's recorded ``curves`` (PPO jobs and GI models); [] when none."""
    charts: list[Chart] = []
    if "accuracy_by_time" in curves:
        acc = _floats(curves.get("accuracy_by_time"))
        centres = [(i + 0.5) / len(acc) for i in range(len(acc))]
        chance = curves.get("chance")
        ref = ("chance", float(chance)) if isinstance(chance, int | float) else None
        charts.append(line_chart("goal-inference accuracy over episode time", centres,
                                 {"accuracy": acc}, x_label="normalised episode time",
                                 y_range=(0.0, 1.0), reference=ref))
        loss = _floats(curves.get("loss"))
        if loss:
            charts.append(line_chart("cross-entropy loss", list(range(1, len(loss) + 1)),
                                     {"loss": loss}, x_label="epoch"))
        return charts
    episodes = _floats(curves.get("episode"))
    if episodes:
        charts.append(line_chart("episode return", episodes,
                                 {"return": _floats(curves.get("episode_return"))}, x_label="episodes"))
        if "episode_completion" in curves:
            charts.append(line_chart("completion", episodes,
                                     {"completion": _floats(curves.get("episode_completion"))},
                                     x_label="episodes", y_range=(0.0, 1.0)))
    updates = curves.get("updates")
    if isinstance(updates, dict):
        xs = _floats(updates.get("env_steps"))
        for title, keys in [("entropy coefficient", ("entropy_coef",)),
                            ("losses", ("pg_loss", "v_loss")),
                            ("policy entropy and KL", ("entropy", "approx_kl"))]:
            present = {k: _floats(updates.get(k)) for k in keys if k in updates}
            if present:
                charts.append(line_chart(title, xs, present,
                                         x_label="environment steps"))
    return charts


def _floats(value: object) -> list[float | None]:
    if not isinstance(value, list):
        return []
    out: list[float | None] = []
    for v in value:
        out.append(float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None)
    return out
