"""Page building: the layout, escaping, tables. Every dynamic value goes through :func:`e`."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from html import escape
from typing import Any
from urllib.parse import quote

NAV = (("/ui", "Environments"), ("/ui/policies", "Policies"), ("/ui/reports", "Evaluations"),
       ("/ui/audit", "Audit"), ("/ui/live", "Live episode"))


def e(value: Any) -> str:
    """HTML-escaped text of ``value`` (quotes too, so it is safe in attributes)."""
    return escape("" if value is None else str(value), quote=True)


def url(*parts: str, **query: Any) -> str:
    """A console URL: path parts percent-encoded (slashes kept), query from keyword arguments."""
    path = "/ui/" + "/".join(quote(p, safe="/@:") for p in parts if p)
    items = [(k, v) for k, v in query.items() if v not in (None, "")]
    if items:
        path += "?" + "&".join(f"{quote(k)}={quote(str(v), safe='')}" for k, v in items)
    return path


def link(href: str, text: Any, **attrs: str) -> str:
    extra = "".join(f' {k.replace("_", "-")}="{e(v)}"' for k, v in attrs.items())
    return f'<a href="{e(href)}"{extra}>{e(text)}</a>'


def table(headers: Sequence[str], rows: Iterable[Sequence[str]], *, cls: str = "",
          empty: str = "nothing yet") -> str:
    """A table of already-rendered cells (escape them with :func:`e` first)."""
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    if not body:
        return f'<p class="muted">{e(empty)}</p>'
    head = "".join(f"<th>{e(h)}</th>" for h in headers)
    thead = f"<thead><tr>{head}</tr></thead>" if any(headers) else ""
    return f'<table class="{e(cls)}">{thead}<tbody>{body}</tbody></table>'


def pretty_json(value: Any) -> str:
    return f"<pre class=\"json\">{e(json.dumps(value, indent=2, sort_keys=True, default=str))}</pre>"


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
    return e(text.replace("T", " ")[:19] + " UTC") if text else ""


def page(title: str, body: str, *, who: str | None = None, active: str = "", script: bool = False) -> str:
    """A whole document: the navigation, who is signed in, ``body``."""
    nav = "".join(f'<a href="{href}" class="{"active" if href == active else ""}">{e(text)}</a>'
                  for href, text in NAV)
    session = (f'<span class="who">signed in as <b>{e(who)}</b></span> '
               f'<form method="post" action="/ui/logout" class="inline"><button>Sign out</button></form>'
               if who else '<a href="/ui/login">Sign in</a>')
    js = '<script src="/ui/static/console.js" defer></script>' if script else ""
    return ("<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{e(title)} · coexist console</title>"
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<link rel="stylesheet" href="/ui/static/console.css">{js}</head><body>'
            f'<header><span class="brand">coexist</span><nav>{nav}</nav><span class="session">{session}'
            f"</span></header><main><h1>{e(title)}</h1>{body}</main></body></html>")


def error_body(status: int, title: str, detail: str, field: str | None = None) -> str:
    named = f' <span class="muted">(field <code>{e(field)}</code>)</span>' if field else ""
    return (f'<div class="error" role="alert" data-status="{status}"><b>{e(status)} {e(title)}</b>: '
            f"{e(detail)}{named}</div>")
