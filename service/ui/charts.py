"""Line charts as inline SVG, drawn on the server: no chart library, nothing fetched by the browser."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from html import escape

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


def line_chart(title: str, xs: Sequence[float | None], series: Mapping[str, Sequence[float | None]], *,
               x_label: str = "", y_range: tuple[float, float] | None = None,
               reference: tuple[str, float] | None = None) -> str:
    """One SVG chart of named series over shared ``xs``; None/NaN points are gaps.

    ``reference`` draws a dashed horizontal line (e.g. chance level) with its label.
    """
    ys_all = [y for ys in series.values() for y in _finite(ys)]
    if reference is not None:
        ys_all.append(reference[1])
    xs_f = [float(i if x is None else x) for i, x in enumerate(xs)]
    if not ys_all or not xs_f:
        return (f'<figure class="chart"><figcaption>{escape(title)}</figcaption>'
                '<p class="muted">no data recorded</p></figure>')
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

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" '
             f'width="{WIDTH}" height="{HEIGHT}" role="img" aria-label="{escape(title)}">',
             f'<rect x="{MARGIN_LEFT}" y="{MARGIN_TOP}" width="{plot_w}" height="{plot_h}" '
             'fill="#fff" stroke="#bbb"/>']
    for t in _ticks(y_lo, y_hi):
        y = sy(t)
        parts.append(f'<line x1="{MARGIN_LEFT}" x2="{WIDTH - MARGIN_RIGHT}" y1="{y:.1f}" y2="{y:.1f}" '
                     'stroke="#eee"/>')
        parts.append(f'<text x="{MARGIN_LEFT - 4}" y="{y + 4:.1f}" text-anchor="end" '
                     f'class="tick">{_label(t)}</text>')
    for t in _ticks(x_lo, x_hi):
        x = sx(t)
        parts.append(f'<text x="{x:.1f}" y="{HEIGHT - MARGIN_BOTTOM + 14}" text-anchor="middle" '
                     f'class="tick">{_label(t)}</text>')
    if x_label:
        parts.append(f'<text x="{MARGIN_LEFT + plot_w / 2:.1f}" y="{HEIGHT - 4}" text-anchor="middle" '
                     f'class="axis">{escape(x_label)}</text>')
    if reference is not None:
        y = sy(reference[1])
        parts.append(f'<line x1="{MARGIN_LEFT}" x2="{WIDTH - MARGIN_RIGHT}" y1="{y:.1f}" y2="{y:.1f}" '
                     'stroke="#888" stroke-dasharray="4 3"/>')
        parts.append(f'<text x="{WIDTH - MARGIN_RIGHT - 4}" y="{y - 4:.1f}" text-anchor="end" '
                     f'class="tick">{escape(reference[0])}</text>')
    for k, (name, ys) in enumerate(series.items()):
        colour = PALETTE[k % len(PALETTE)]
        runs: list[list[tuple[float, float]]] = [[]]
        for x, value in zip(xs_f, ys, strict=False):
            if value is None or not math.isfinite(float(value)):
                runs.append([])
            else:
                runs[-1].append((sx(x), sy(float(value))))
        for run in runs:
            if len(run) > 1:
                points = " ".join(f"{px:.1f},{py:.1f}" for px, py in run)
                parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.6" '
                             f'points="{points}"/>')
            if len(run) <= 12:
                parts += [f'<circle cx="{px:.1f}" cy="{py:.1f}" r="2.6" fill="{colour}"/>'
                          for px, py in run]
        parts.append(f'<text x="{MARGIN_LEFT + 6 + 110 * k}" y="{MARGIN_TOP - 8}" fill="{colour}" '
                     f'class="legend">■ {escape(name)}</text>')
    parts.append("</svg>")
    return (f'<figure class="chart" data-chart="{escape(title)}"><figcaption>{escape(title)}'
            f'</figcaption>{"".join(parts)}</figure>')


def training_charts(curves: dict[str, object]) -> list[str]:
    """The charts of a version's recorded ``curves`` (PPO jobs and GI models); [] when none."""
    charts: list[str] = []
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
