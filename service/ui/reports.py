"""Evaluation reports on disk: every directory under the reports root holding a ``results.json``."""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MAX_DEPTH = 4
MAX_REPORTS = 200
FIGURE = re.compile(r"^[A-Za-z0-9_.-]+\.png$")


@dataclass(frozen=True)
class Report:
    """One evaluation run: where it is, its scenario and per-method summary, its figures."""

    name: str
    """Its path relative to the reports root (POSIX), which names it in URLs."""
    path: Path
    mtime: float
    scenario: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    figures: tuple[str, ...] = ()
    error: str | None = None


def find_reports(root: Path) -> list[Report]:
    """The reports under ``root``, newest first (unreadable ones listed with their error)."""
    if not root.is_dir():
        return []
    found: list[Report] = []
    root = root.resolve()
    for dirpath, dirnames, filenames in os.walk(root):
        depth = len(Path(dirpath).relative_to(root).parts)
        # Artifact stores can hold thousands of entries and never a report.
        dirnames[:] = [d for d in dirnames if depth < MAX_DEPTH and d not in ("artifacts", "sha256")
                       and not d.startswith(".")]
        if "results.json" in filenames:
            found.append(load_report(root, Path(dirpath)))
            if len(found) >= MAX_REPORTS:
                break
    return sorted(found, key=lambda r: (-r.mtime, r.name))


def load_report(root: Path, directory: Path) -> Report:
    results = directory / "results.json"
    name = directory.relative_to(root).as_posix() or "."
    figures = tuple(sorted(p.name for p in directory.iterdir() if FIGURE.match(p.name)))
    mtime = results.stat().st_mtime
    try:
        payload = json.loads(results.read_text())
    except (OSError, ValueError) as exc:
        return Report(name, directory, mtime, figures=figures, error=f"results.json unreadable: {exc}")
    if not isinstance(payload, dict):
        return Report(name, directory, mtime, figures=figures, error="results.json is not an object")
    scenario = payload.get("scenario") if isinstance(payload.get("scenario"), dict) else {}
    summary = payload.get("summary") if isinstance(payload.get("summary"), dict) else {}
    return Report(name, directory, mtime, scenario or {}, summary or {}, figures)


def figure_path(root: Path, report: str, figure: str) -> Path | None:
    """The file of one report's figure, or None for anything outside the root or not a PNG there."""
    if not FIGURE.match(figure):
        return None
    base = root.resolve()
    candidate = (base / report / figure).resolve()
    if not candidate.is_relative_to(base) or not candidate.is_file():
        return None
    if not (candidate.parent / "results.json").is_file():
        return None
    return candidate
