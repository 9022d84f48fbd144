"""What each console page shows: the store's data gathered for its template (``templates/``).

Each function returns a page's template context; errors are raised as service errors, which the
routes render as error pages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson

from policy_store.entities import Alias, PolicyVersion, jsonable, parse_policy_id
from policy_store.store import PolicyStore
from service.errors import InvalidRequestError, NotFoundError, store_call
from service.ui import charts, reports
from service.ui.episodes import METHODS
from service.ui.templating import url

MAX_VERSION_PAGES = 20
KINDS = ("task", "interaction", "goal_inference", "joint")
REPORT_METRICS = ("focal_completed", "others_completed", "focal_reward", "team_reward")


def whole_number(text: str, *, allow_zero: bool = False, field: str = "version") -> int:
    """``text`` as a positive whole number (or zero), or a 422 naming ``field``."""
    if not text.strip().isdigit() or (int(text) == 0 and not allow_zero) or int(text) > 2**31 - 1:
        raise InvalidRequestError(f"{field} must be a positive whole number, got {text!r}", field)
    return int(text)


def all_versions(store: PolicyStore, env: str | None = None, kind: str | None = None,
                 goal: str | None = None) -> list[PolicyVersion]:
    """Every version (of ``env``, ``kind``, ``goal``), up to MAX_VERSION_PAGES pages of the store's
    listing."""
    out: list[PolicyVersion] = []
    token = None
    for _ in range(MAX_VERSION_PAGES):
        page = store.list_versions(env=env, kind=kind, goal=goal, limit=1000, page_token=token)
        out += page.items
        token = page.next_token
        if token is None:
            break
    return out


def goal_tag(goal: str, kinds: set[str]) -> dict[str, str]:
    """A goal, marked by which of its policies the default alias serves."""
    return {"name": goal, "marks": " ".join(f"served-{k}" for k in sorted(kinds & {"task", "interaction"})),
            "title": ", ".join(sorted(kinds)) or "no policy served"}


def environments(store: PolicyStore, default_alias: str) -> dict[str, Any]:
    counts: dict[str, int] = {}
    for pid in store.list_policies():
        counts[pid.env] = counts.get(pid.env, 0) + 1
    served: dict[tuple[str, str], set[str]] = {}
    for a in store.list_aliases():
        if a.name == default_alias and not a.version_deprecated:
            served.setdefault((a.policy.env, a.policy.goal), set()).add(a.policy.kind.value)
    rows = [{"env": env, "policies": counts.get(env.name, 0),
             "goals": [goal_tag(g, served.get((env.name, g), set())) for g in env.goals]}
            for env in store.list_environments()]
    return {"default_alias": default_alias, "rows": rows}


def policies(store: PolicyStore, env: str | None, kind: str | None) -> dict[str, Any]:
    with store_call("kind"):
        pids = store.list_policies(env=env or None, kind=kind or None)
    versions: dict[str, list[PolicyVersion]] = {}
    for v in all_versions(store, env or None):
        versions.setdefault(v.policy.name, []).append(v)
    aliases: dict[str, list[Alias]] = {}
    for a in store.list_aliases():
        aliases.setdefault(a.policy.name, []).append(a)
    rows = []
    for pid in pids:
        mine = versions.get(pid.name, [])
        rows.append({"policy": pid, "versions": len(mine), "aliases": aliases.get(pid.name, []),
                     "latest": max(mine, key=lambda v: v.number) if mine else None})
    return {"envs": sorted({p.env for p in store.list_policies()}), "env": env, "kinds": KINDS, "kind": kind,
            "rows": rows}


def policy(store: PolicyStore, name: str, *, moved: str | None, can_write: bool) -> dict[str, Any]:
    with store_call("policy"):
        pid = parse_policy_id(name)
        aliases = store.list_aliases(pid)
    mine = sorted(all_versions(store, pid.env, pid.kind.value, pid.goal), key=lambda v: -v.number)
    if not mine:
        raise NotFoundError(f"policy {name!r} has no versions", "policy")
    return {"policy": pid, "aliases": aliases, "versions": mine, "moved": moved, "can_write": can_write,
            "alias_names": sorted({a.name for a in aliases} | {"production", "staging"})}


def version(store: PolicyStore, ref: str) -> dict[str, Any]:
    with store_call("ref"):
        v = store.get_version(ref)
    curves = v.metadata.get("curves")
    return {"v": v, "charts": charts.training_charts(curves) if isinstance(curves, dict) else [],
            "metadata": {k: val for k, val in v.metadata.items() if k != "curves"}}


def confirm_move(store: PolicyStore, name: str, alias: str, version: str, csrf: str) -> dict[str, Any]:
    target = whole_number(version)
    with store_call("alias"):
        pid = parse_policy_id(name)
        if not alias:
            raise InvalidRequestError("name the alias to move", "alias")
        store.get_version(f"{pid.name}@{target}")
        current = next((a for a in store.list_aliases(pid) if a.name == alias), None)
    return {"policy": pid, "alias": alias, "target": target, "current": current, "csrf": csrf}


@dataclass(frozen=True)
class ReportColumn:
    """One report as the reports page shows it: a row of formatted statistics per method."""

    report: reports.Report
    rows: list[list[str]]
    combinations: int


def stat_text(stat: Any) -> str:
    """A summary statistic as ``mean ± ci95`` (two decimals), "–" when it has no finite mean."""
    mean, ci = (stat.get("mean"), stat.get("ci95")) if isinstance(stat, dict) else (None, None)
    if not (isinstance(mean, int | float) and math.isfinite(mean)):
        return "–"
    text = f"{mean:.2f}"
    if isinstance(ci, int | float) and math.isfinite(ci):
        text += f" ± {ci:.2f}"
    return text


def report_column(report: reports.Report) -> ReportColumn:
    rows = [[method, *(stat_text(stats.get(m)) for m in REPORT_METRICS), str(stats.get("episodes", ""))]
            for method, stats in report.summary.items() if isinstance(stats, dict)]
    return ReportColumn(report, rows, len(report.scenario.get("combinations", []) or []))


def evaluation_reports(root: Path, chosen: list[str]) -> dict[str, Any]:
    """The reports under ``root``; those ``chosen`` side by side (the two newest when none is)."""
    found = reports.find_reports(root)
    names = {r.name for r in found}
    unknown = [c for c in chosen if c not in names]
    if unknown:
        raise NotFoundError(f"no report {unknown[0]!r} under {root}", "run")
    shown = [r for r in found if r.name in chosen] if chosen else found[:2]
    return {"reports_dir": root, "found": found, "shown": shown, "columns": [report_column(r) for r in shown]}


def audit(store: PolicyStore, *, subject: str, action: str, actor: str, page_token: str,
          limit: str) -> dict[str, Any]:
    size = whole_number(limit, field="limit")
    with store_call():
        events = store.audit(subject_prefix=subject or None, action=action or None, actor=actor or None,
                             limit=size, page_token=page_token or None)
    rows = [{"event": ev, "details": orjson.dumps(jsonable(ev.details)).decode() if ev.details else ""}
            for ev in events.items]
    next_page = (url("audit", subject=subject, action=action, actor=actor, limit=limit,
                     page_token=events.next_token) if events.next_token else None)
    return {"subject": subject, "action": action, "actor": actor, "limit": limit, "rows": rows,
            "next_page": next_page}


def live(store: PolicyStore) -> dict[str, Any]:
    """The live episode's choices: the registered environments the store declares, the methods."""
    from trainer import envs

    declared = {env.name for env in store.list_environments()}
    return {"env_names": [n for n in envs.names() if n in declared], "methods": METHODS}
