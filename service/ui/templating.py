"""The console's templates (``service/ui/templates``, package data) and the helpers they call.

Autoescaping is on for every template: a value is HTML-escaped (quotes too) wherever it is
printed, unless it is :class:`markupsafe.Markup`, which nothing in the console builds from data.
"""

from __future__ import annotations

import json
from functools import cache
from typing import Any
from urllib.parse import quote

from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

NAV = (("/ui", "Environments"), ("/ui/policies", "Policies"), ("/ui/reports", "Evaluations"),
       ("/ui/audit", "Audit"), ("/ui/live", "Live episode"))


def url(*parts: str, **query: Any) -> str:
    """A console URL: path parts percent-encoded (slashes kept), query from keyword arguments."""
    path = "/ui/" + "/".join(quote(p, safe="/@:") for p in parts if p)
    items = [(k, v) for k, v in query.items() if v not in (None, "")]
    if items:
        path += "?" + "&".join(f"{quote(k)}={quote(str(v), safe='')}" for k, v in items)
    return path


def human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"


def when(value: Any) -> str:
    """A timestamp as ``YYYY-MM-DD HH:MM:SS UTC`` (datetimes or ISO strings)."""
    text = value.isoformat() if hasattr(value, "isoformat") else str(value)
    return text.replace("T", " ")[:19] + " UTC" if text else ""


def pretty_json(value: Any) -> str:
    return json.dumps(value, indent=2, sort_keys=True, default=str)


@cache
def environment() -> Environment:
    """The templates' environment, built once: found in the installed ``service.ui`` package."""
    env = Environment(loader=PackageLoader("service.ui", "templates"),
                      autoescape=select_autoescape(["html"], default_for_string=True, default=True),
                      undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.globals.update(url=url, nav=NAV)
    env.filters.update(when=when, human_bytes=human_bytes, pretty_json=pretty_json,
                       f1=lambda v: f"{v:.1f}")
    return env


def render(template: str, **context: Any) -> str:
    """The page ``template`` (a name under ``templates/``) rendered with ``context``."""
    return environment().get_template(template).render(**context)
