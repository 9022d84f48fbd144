"""The paper's claims tested on the figures files, and docs/results.md rendered from them.

``coexist results`` without ``--figure``: every claim of the paper (:data:`trainer.results.CLAIMS`)
is tested on the scenarios' figures files that :func:`trainer.results.measure` wrote — Welch's
two-sample t-test or an equivalence test (TOST) over the per-training-seed means
(:mod:`trainer.stats`) — and the report is written with the paper's number, ours, p and the
verdict, and a chart per figure drawn like the paper's. A claim whose scenario has no figures file
is listed as not measured. Nothing in the report is typed by hand.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer import stats
from trainer.evaluate import TIME_BINS
from trainer.results import CLAIMS, FIGURE_TITLES, FIGURES, FORMAT, SCENARIOS, TRAINING, Claim


@dataclass
class Verdict:
    """A claim, tested."""

    claim: Claim
    verdict: str
    a: dict[str, Any] | None = None
    b: dict[str, Any] | None = None
    test: dict[str, Any] | None = None
    why: str = ""
    episodes: int = 0
    seeds: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _values(figures: dict[str, Any], method: str, metric: str) -> list[float] | None:
    if metric.endswith("_return") and "kinds" in figures:  # Fig. 5: <kind>_return, first/last tenth
        kind = figures["kinds"].get(metric.removesuffix("_return"))
        return None if kind is None else [float(v) for v in kind[method]]
    if metric == "gi":  # method is gi_bin_<k> of the entropy method's curve
        entry = figures["methods"].get("entropy", {})
        if "gi_hits_per_seed" not in entry:
            return None
        k = int(method.rsplit("_", 1)[1])
        return [h[k] / c[k] if c[k] else math.nan
                for h, c in zip(entry["gi_hits_per_seed"], entry["gi_counts_per_seed"], strict=True)]
    entry = figures["methods"].get(method)
    return None if entry is None else [float(v) for v in entry["per_seed"][metric]]


def judge(claim: Claim, figures: dict[str, Any] | None) -> Verdict:
    """Test one claim on a scenario's figures file (None: not measured)."""
    if figures is None:
        return Verdict(claim, stats.NOT_MEASURED, why="no figures file for this scenario")
    a, b = _values(figures, claim.a, claim.metric), _values(figures, claim.b, claim.metric)
    if a is None or b is None:
        if "kinds" in figures:
            return Verdict(claim, stats.NOT_MEASURED, why=f"no {claim.metric} curves in the store")
        lacking = claim.b if a is not None else claim.a
        name = "entropy" if claim.metric == "gi" else lacking
        why = figures.get("missing_methods", {}).get(name, f"{name} was not evaluated")
        return Verdict(claim, stats.NOT_MEASURED, why=why)
    if claim.expected == "equal":
        assert claim.margin is not None
        margin = claim.margin * abs(float(np.nanmean(b))) if claim.relative else claim.margin
        if not margin > 0:  # a relative margin of a zero mean: no tie can be tested
            return Verdict(claim, stats.NOT_MEASURED, why=f"{claim.b}'s mean is 0: no relative margin")
        test = stats.equivalence(a, b, margin)
    else:
        test = stats.welch(a, b)
    verdict = stats.verdict(test, claim.expected)
    method_entry = {} if "kinds" in figures else figures["methods"].get(
        "entropy" if claim.metric == "gi" else claim.a, {})
    return Verdict(claim, verdict, a=stats.mean_ci(a).to_dict(), b=stats.mean_ci(b).to_dict(),
                   test=test.to_dict(), episodes=int(method_entry.get("episodes", 0)),
                   seeds=len(figures["training_seeds"]))


def load_figures(figures_dir: Path) -> dict[str, dict[str, Any]]:
    """Every scenario's figures file in ``figures_dir``, by scenario key."""
    out = {}
    for key in (*TRAINING, *SCENARIOS):
        path = figures_dir / f"{key}.json"
        if path.exists():
            data = json.loads(path.read_text())
            if data.get("format") != FORMAT:
                raise ValueError(f"{path} is not a {FORMAT} figures file")
            out[key] = data
    return out


def _fmt_stat(s: dict[str, Any] | None, metric: str) -> str:
    if s is None or s["mean"] is None or math.isnan(s["mean"]):
        return "–"
    digits = 1 if metric in ("team_reward", "focal_reward", "steps") else 3
    ci = "" if s["ci95"] is None or math.isnan(s["ci95"]) else f" ± {s['ci95']:.{digits}f}"
    return f"{s['mean']:.{digits}f}{ci}"


def _fmt_p(test: dict[str, Any] | None) -> str:
    if test is None or test["p"] is None or math.isnan(test["p"]):
        return "–"
    p = test["p"]
    return f"{p:.2g}" if p >= 1e-4 else "< 1e-4"


METRIC_NAMES = {"focal_completed": "focal completion", "others_completed": "others' completion",
                "focal_reward": "focal reward", "team_reward": "team reward", "steps": "episode steps",
                "gi": "GI accuracy", "task_return": "task learners' return",
                "interaction_return": "interaction learners' return"}


def _label(side: str) -> str:
    """A claim's side as the report names it: methods as they are, Fig. 9's ``gi_bin_5`` as
    "bin 5", Fig. 5's ``last_tenth`` as "last tenth"."""
    if side.startswith("gi_bin_"):
        return side.replace("gi_bin_", "bin ")
    return side.replace("_", " ") if side.endswith("_tenth") else side


def render(figures_dir: Path, out: Path) -> list[Verdict]:
    """Test every claim on the figures files and write the report (``out``) with a chart per
    figure beside it (``<out dir>/results/fig-<N>.png``)."""
    figures = load_figures(figures_dir)
    verdicts = [judge(c, figures.get(c.scenario)) for c in CLAIMS]
    charts = _charts(figures, out.parent / "results")
    base = out.parent.resolve()
    rel = figures_dir.resolve().relative_to(base) if figures_dir.resolve().is_relative_to(base) \
        else figures_dir
    lines = ["# Results: the paper's experiments, measured", "",
             "Generated by `coexist results` from the figures files in "
             f"`{rel}/` (each written by `coexist results --figure N`); nothing here is typed by hand.",
             "", "Protocol (the paper's §4): per training seed, 300 episodes per scenario (100 setups × "
             "3 goal combinations, spread evenly over a scenario's combinations); the focal agent runs "
             "the policies of its training seed, the others the task policies of the next training "
             "seed, so partners were not the ones the helpers and the goal-inference model trained "
             "beside. Every figure is a mean over training seeds ± the half-width of a 95% Student-t "
             "interval over the per-seed means. Every verdict is a test over those per-seed means "
             "(α = 0.05): Welch's two-sample t-test for \"A beats B\" (*reversed*: significant the "
             "other way), two one-sided Welch tests (TOST) for \"A and B tie within a margin\". "
             "Readings of these figures, with what was trained and run, are the dated reports in "
             "`docs/reports/`.", "",
             "## Findings", "",
             "| fig. | scenario | claim | the paper | A | B | p | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for v in verdicts:
        c = v.claim
        label_a, label_b = _label(c.a), _label(c.b)
        if v.verdict == stats.NOT_MEASURED:
            cells = ["–", "–", "–", f"not measured: {v.why}"]
        else:
            margin = ""
            if v.test and v.test.get("margin") is not None:
                margin = f" (margin {v.test['margin']:.3g})"
            cells = [f"{label_a} {_fmt_stat(v.a, c.metric)}", f"{label_b} {_fmt_stat(v.b, c.metric)}",
                     _fmt_p(v.test) + margin, f"**{v.verdict}**" if v.verdict != stats.REPRODUCED
                     else v.verdict]
        lines.append(f"| {c.figure} | {c.scenario} | {c.text} ({METRIC_NAMES.get(c.metric, c.metric)}) | "
                     f"{c.paper} | " + " | ".join(cells) + " |")
    counts = {k: sum(v.verdict == k for v in verdicts) for k in
              (stats.REPRODUCED, stats.NOT_REPRODUCED, stats.REVERSED, stats.NOT_MEASURED)}
    lines += ["", "Of " + str(len(verdicts)) + " claims: "
              + ", ".join(f"{n} {k}" for k, n in counts.items()) + ".", ""]
    lines += ["## Figures", ""]
    for number in sorted(FIGURES, key=int):
        mine = [v for v in verdicts if v.claim.figure == number]
        measured = [v for v in mine if v.verdict != stats.NOT_MEASURED]
        held = sum(v.verdict == stats.REPRODUCED for v in measured)
        overall = ("not measured" if not measured else "reproduced" if held == len(measured)
                   else "reversed" if all(v.verdict == stats.REVERSED for v in measured)
                   else "not reproduced" if held == 0 else "partly reproduced")
        unmeasured = len(mine) - len(measured)
        lines += [f"### Fig. {number}: {FIGURE_TITLES[number]}", "",
                  f"Verdict: **{overall}** ({held} of {len(measured)} measured claims reproduced"
                  + (f"; {unmeasured} not measured" if unmeasured else "")
                  + f"; reproduce with `coexist results --figure {number}`).", ""]
        for key in FIGURES[number]:
            f = figures.get(key)
            if f is None:
                lines.append(f"- `{key}`: not measured (no figures file).")
                continue
            env = TRAINING.get(key) or SCENARIOS[key].env
            # what trained the versions this file played (older files: those of Fig. 5's file)
            training = f.get("training") or figures.get(f"training-{env}", {}).get("training", {})
            if "kinds" in f:
                kinds = ", ".join(f"{k}: {v['goals']} goals × {v['seeds']} seeds"
                                  for k, v in f["kinds"].items())
                lines.append(f"- `{key}`: {len(f['training_seeds'])} training seeds ({kinds}); training "
                             f"{training.get('cpu_hours', '?')} CPU-h; commit {f['commit'][:7]}, "
                             f"{f['when']}.")
                continue
            lines.append(
                f"- `{key}`: {len(f['training_seeds'])} training seeds, {f['episodes']:,} episodes "
                f"({f['episodes_per_seed_per_combination']} per combination per seed per method), "
                f"{f['episodes_per_s']} episodes/s; evaluation {f['wall_time_s'] / 3600:.2f} CPU-h, "
                f"training {training.get('cpu_hours', '?')} CPU-h; commit {f['commit'][:7]}, {f['when']}.")
            for m, why in f.get("missing_methods", {}).items():
                lines.append(f"  - {m} not evaluated: {why}.")
            link = f.get("entropy_and_steps")
            if link is not None and number == "10" and link["rho"] is not None \
                    and not math.isnan(link["rho"]):
                lines.append(f"  - task-policy entropy against episode length (entropy blending, "
                             f"{link['n']} episodes): Spearman ρ = {link['rho']:.3f}, p = {link['p']:.2g}.")
        if number in charts:
            lines += ["", f"![Fig. {number}](results/{charts[number].name})"]
        lines.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    (figures_dir / "verdicts.json").write_text(
        json.dumps([v.to_dict() for v in verdicts], indent=1, default=str) + "\n")
    return verdicts


_BARS = {"7": ("focal_completed", "others_completed"), "8": ("team_reward",), "10": ("team_reward",),
         "11": ("team_reward",)}
_ORDER = ("entropy", "equal", "perfect_gi", "joint", "gpl", "task")


def _charts(figures: dict[str, dict[str, Any]], out_dir: Path) -> dict[str, Path]:
    """Bar charts (mean over training seeds, 95% interval) per figure, one panel per scenario, and
    Fig. 9's accuracy curve with its standard deviation over seeds shaded, as the paper draws them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for number, keys in FIGURES.items():
        present = [k for k in keys if k in figures]
        if not present:
            continue
        fig, axes = plt.subplots(1, len(present), figsize=(4.2 * len(present), 3.4), squeeze=False)
        for ax, key in zip(axes[0], present, strict=True):
            f = figures[key]
            if number == "5":
                _training_curves(ax, f)
            elif number == "9":
                _gi_curve(ax, f)
            else:
                _bars(ax, f, _BARS[number], number)
            ax.set_title(f"{key} ({len(f['training_seeds'])} seeds)", fontsize=9)
        fig.tight_layout()
        path = out_dir / f"fig-{number}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written[number] = path
    return written


def _bars(ax: Any, f: dict[str, Any], metrics: tuple[str, ...], number: str) -> None:
    shown = {"7": ("entropy", "joint"), "11": ("entropy", "equal")}.get(number, _ORDER)
    methods = [m for m in _ORDER if m in f["methods"] and m in shown]
    width = 0.8 / len(metrics)
    xs = np.arange(len(methods))
    for k, metric in enumerate(metrics):
        summaries = [stats.mean_ci(f["methods"][m]["per_seed"][metric]) for m in methods]
        ax.bar(xs + (k - (len(metrics) - 1) / 2) * width, [s.mean for s in summaries], width,
               yerr=[0.0 if math.isnan(s.ci95) else s.ci95 for s in summaries], capsize=3,
               label=METRIC_NAMES[metric])
        if number == "7" and "task" in f["methods"]:  # the paper's red line: the task policy alone
            ax.axhline(stats.mean_ci(f["methods"]["task"]["per_seed"][metric]).mean, color="red",
                       lw=1, ls="--" if k else "-")
    ax.set_xticks(xs, methods, fontsize=8)
    if len(metrics) > 1:
        ax.legend(frameon=False, fontsize=7)
    ax.set_ylabel(METRIC_NAMES[metrics[0]] if len(metrics) == 1 else "completion rate", fontsize=8)


def _training_curves(ax: Any, f: dict[str, Any]) -> None:
    """Fig. 5: the return over training, mean over seeds, their standard deviation shaded."""
    for kind, entry in f["kinds"].items():
        curves = np.array(entry["curve_per_seed"])
        xs = (np.arange(curves.shape[1]) + 0.5) / curves.shape[1]
        mean, sd = curves.mean(axis=0), curves.std(axis=0)
        ax.plot(xs, mean, label=kind)
        ax.fill_between(xs, mean - sd, mean + sd, alpha=0.25)
    ax.set_xlabel("fraction of training episodes", fontsize=8)
    ax.set_ylabel("episode return (mean over goals)", fontsize=8)
    ax.legend(frameon=False, fontsize=7)


def _gi_curve(ax: Any, f: dict[str, Any]) -> None:
    entry = f["methods"].get("entropy", {})
    if "gi_hits_per_seed" not in entry:
        return
    acc = np.array([[h / c if c else np.nan for h, c in zip(hs, cs, strict=True)]
                    for hs, cs in zip(entry["gi_hits_per_seed"], entry["gi_counts_per_seed"], strict=True)])
    centres = (np.arange(TIME_BINS) + 0.5) / TIME_BINS
    mean, sd = np.nanmean(acc, axis=0), np.nanstd(acc, axis=0)
    ax.plot(centres, mean, marker="o")
    ax.fill_between(centres, mean - sd, mean + sd, alpha=0.25)
    ax.set_ylim(0, 1)
    ax.set_xlabel("normalised episode time", fontsize=8)
    ax.set_ylabel("goal-inference accuracy", fontsize=8)
