"""The console's routes: server-rendered pages under /ui, and small JSON endpoints for the live episode.

Authentication is the API's: a bearer token with scopes, checked by the same
:class:`service.auth.Authenticator`. A browser signs in once; the token then travels in an HttpOnly,
SameSite=Strict cookie (``Authorization: Bearer`` works too). Pages need ``read``, moving an alias
``write`` (with a compare-and-set and a confirmation step), the live episode ``infer`` when the
service requires it.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from policy_store.entities import Alias, PolicyVersion, jsonable, parse_policy_id
from policy_store.errors import StoreError
from policy_store.store import PolicyStore
from service.auth import Authenticator
from service.engine import Engine
from service.errors import (
    ForbiddenError,
    InvalidRequestError,
    NotFoundError,
    ServiceError,
    UnauthorizedError,
    from_store_error,
    store_call,
)
from service.ui import assets, charts, reports
from service.ui.episodes import METHODS, LiveEpisodes
from service.ui.html import e, error_body, human_bytes, link, page, pretty_json, table, url, when

COOKIE = "coexist_console"
MAX_VERSION_PAGES = 20


class ConsoleSettings(BaseSettings):
    """How the console runs (``COEXIST_*`` variables, read when the app is built)."""

    model_config = SettingsConfigDict(env_prefix="COEXIST_", extra="ignore")

    reports_dir: Path = Field(default=Path("runs"), description="Where evaluation reports are found.")
    console_live_episodes: int = Field(default=8, ge=1, le=256, description="Most live episodes at once.")
    console_idle_s: float = Field(default=300.0, gt=0, description="A live episode idle this long closes.")


def _html(body: str, status: int = 200) -> HTMLResponse:
    return HTMLResponse(body, status_code=status, headers={"cache-control": "no-store"})


def _csrf(secret: str) -> str:
    """A form field bound to the session's token: a page of another site cannot know it."""
    return hashlib.sha256(b"coexist-console-form:" + secret.encode()).hexdigest()[:32]


class Session:
    """Who is asking: the token secret presented (cookie or header) and what it may do."""

    def __init__(self, request: Request, auth: Authenticator) -> None:
        self.auth = auth
        header = request.headers.get("authorization")
        cookie = request.cookies.get(COOKIE)
        if header is None and cookie:
            header = f"Bearer {cookie}"
        self.header = header
        self.secret = (header or "").partition(" ")[2].strip()
        self.name: str | None = None
        self.scopes: tuple[str, ...] = ()

    def require(self, scope: str) -> None:
        token = self.auth.check(self.header, scope)
        if token is not None:
            self.name, self.scopes = token.name, tuple(token.scopes)

    def allows(self, scope: str) -> bool:
        try:
            token = self.auth.check(self.header, scope)
        except ServiceError:
            return False
        return token is not None

    @property
    def actor(self) -> str:
        return f"token:{self.name}" if self.name else "anonymous"


def console_router(engine: Engine, auth: Authenticator, settings: ConsoleSettings | None = None) -> APIRouter:
    """The /ui routes over ``engine`` (and its store), checked by ``auth``."""
    settings = settings or ConsoleSettings()
    store: PolicyStore = engine.store
    live = LiveEpisodes(engine, capacity=settings.console_live_episodes, idle_s=settings.console_idle_s)
    ui = APIRouter(prefix="/ui", include_in_schema=False)

    def render(request: Request, title: str, active: str, build: Callable[[Session], str], *,
               scope: str = "read", script: bool = False) -> HTMLResponse:
        """A page: sign-in checked, ``build`` run, service errors shown as an error page (never a 500)."""
        session = Session(request, auth)
        try:
            session.require(scope)
            return _html(page(title, build(session), who=session.name, active=active, script=script))
        except UnauthorizedError as exc:
            return _html(page("Sign in", error_body(401, "Unauthorized", exc.message) + _login_form(
                request.url.path)), 401)
        except ServiceError as exc:
            with contextlib.suppress(ServiceError):
                session.require("read")  # to say who is signed in on the error page
            return _html(page(exc.title, error_body(exc.status, exc.title, exc.message, exc.field),
                              who=session.name, active=active), exc.status)
        except StoreError as exc:
            err = from_store_error(exc)
            return _html(page(err.title, error_body(err.status, err.title, err.message, err.field),
                              who=session.name, active=active), err.status)

    # -- sign-in ------------------------------------------------------------------------------

    @ui.get("/login")
    def login_page(next: str = "/ui") -> HTMLResponse:
        return _html(page("Sign in", _login_form(next)))

    @ui.post("/login")
    async def login(request: Request) -> Response:
        form = await request.form()
        secret = str(form.get("token", "")).strip()
        target = _safe_next(str(form.get("next", "/ui")))
        try:
            auth.check(f"Bearer {secret}", "read")
        except ServiceError as exc:
            return _html(page("Sign in", error_body(exc.status, exc.title, exc.message, "token")
                              + _login_form(target)), exc.status)
        response = RedirectResponse(target, status_code=303)
        response.set_cookie(COOKIE, secret, httponly=True, samesite="strict", path="/ui",
                            secure=request.url.scheme == "https", max_age=12 * 3600)
        return response

    @ui.post("/logout")
    def logout() -> Response:
        response = RedirectResponse("/ui/login", status_code=303)
        response.delete_cookie(COOKIE, path="/ui")
        return response

    @ui.get("/static/console.css")
    def css() -> Response:
        return Response(assets.CSS, media_type="text/css", headers={"cache-control": "max-age=300"})

    @ui.get("/static/console.js")
    def js() -> Response:
        return Response(assets.JS, media_type="text/javascript", headers={"cache-control": "max-age=300"})

    # -- the store ------------------------------------------------------------------------------

    @ui.get("")
    @ui.get("/")
    def environments(request: Request) -> HTMLResponse:
        def build(_: Session) -> str:
            counts: dict[str, int] = {}
            for pid in store.list_policies():
                counts[pid.env] = counts.get(pid.env, 0) + 1
            served: dict[tuple[str, str], set[str]] = {}
            for a in store.list_aliases():
                if a.name == engine.settings.default_alias and not a.version_deprecated:
                    served.setdefault((a.policy.env, a.policy.goal), set()).add(a.policy.kind.value)
            rows = []
            for env in store.list_environments():
                shapes = "<br>".join(f"{e(k)}: <code>{e('×'.join(map(str, v)))}</code>"
                                     for k, v in env.observation_shapes.items())
                goals = " ".join(_goal_tag(g, served.get((env.name, g), set())) for g in env.goals)
                rows.append([link(url("policies", env=env.name), env.name), goals, shapes,
                             e(env.action_count),
                             link(url("policies", env=env.name), counts.get(env.name, 0)),
                             when(env.created_at)])
            legend = (f'<p class="muted">Goals: <span class="tag served-task">task</span> a '
                      f"{e(engine.settings.default_alias)} task policy, "
                      '<span class="tag served-interaction">interaction</span> an interaction policy, '
                      '<span class="tag served-task served-interaction">both</span>.</p>')
            return legend + table(["environment", "goals", "observation shapes", "actions", "policies",
                                   "declared"], rows,
                                  empty="no environment is declared yet (coexist store envs register --all)")
        return render(request, "Environments and goals", "/ui", build)

    def all_versions(env: str | None = None) -> list[PolicyVersion]:
        out: list[PolicyVersion] = []
        token = None
        for _ in range(MAX_VERSION_PAGES):
            page_ = store.list_versions(env=env, limit=1000, page_token=token)
            out += page_.items
            token = page_.next_token
            if token is None:
                break
        return out

    @ui.get("/policies")
    def policies(request: Request, env: str | None = None, kind: str | None = None) -> HTMLResponse:
        def build(_: Session) -> str:
            with store_call("kind"):
                pids = store.list_policies(env=env or None, kind=kind or None)
            versions: dict[str, list[PolicyVersion]] = {}
            for v in all_versions(env or None):
                versions.setdefault(v.policy.name, []).append(v)
            aliases: dict[str, list[Alias]] = {}
            for a in store.list_aliases():
                aliases.setdefault(a.policy.name, []).append(a)
            rows = []
            for pid in pids:
                mine = versions.get(pid.name, [])
                latest = max(mine, key=lambda v: v.number) if mine else None
                tags = " ".join(f'<span class="tag alias">{e(a.name)} → @{e(a.version)}</span>'
                                for a in aliases.get(pid.name, []))
                rows.append([link(url("policy", pid.name), pid.name, data_policy=pid.name), e(pid.kind.value),
                             e(pid.goal or "–"), e(len(mine)), tags or '<span class="muted">none</span>',
                             when(latest.registered_at) if latest else ""])
            envs = sorted({p.env for p in store.list_policies()})
            options = "".join(f'<option value="{e(n)}"{" selected" if n == env else ""}>{e(n)}</option>'
                              for n in envs)
            kinds = "".join(f'<option{" selected" if k == kind else ""}>{k}</option>'
                            for k in ("task", "interaction", "goal_inference", "joint"))
            filters = (f'<form class="filters" method="get"><label>environment <select name="env">'
                       f'<option value="">all</option>{options}</select></label>'
                       f'<label>kind <select name="kind">'
                       f'<option value="">all</option>{kinds}</select></label><button>Filter</button></form>')
            return filters + table(["policy", "kind", "goal", "versions", "aliases", "last registered"], rows,
                                   cls="policies", empty="no policy matches")
        return render(request, "Policies", "/ui/policies", build)

    @ui.get("/policy/{name:path}")
    def policy(request: Request, name: str, moved: str | None = None) -> HTMLResponse:
        def build(session: Session) -> str:
            with store_call("policy"):
                pid = parse_policy_id(name)
                aliases = store.list_aliases(pid)
            mine = sorted((v for v in all_versions(pid.env) if v.policy == pid), key=lambda v: -v.number)
            if not mine:
                raise NotFoundError(f"policy {name!r} has no versions", "policy")
            out = []
            if moved:
                out.append(f'<div class="notice" id="moved">{e(moved)}</div>')
            alias_rows = [[f'<span class="tag alias">{e(a.name)}</span>',
                           link(url("version", f"{pid.name}@{a.version}"), f"@{a.version}"),
                           when(a.updated_at), e(a.updated_by),
                           link(url("audit", subject=f"{pid.name}:{a.name}"), "history")]
                          for a in aliases]
            out.append("<h2>Aliases</h2>" + table(["alias", "version", "since", "by", ""], alias_rows,
                                                  cls="aliases", empty="no alias points at this policy"))
            out.append(_move_form(pid.name, aliases, mine, session))
            rows = []
            for v in mine:
                lineage = "<br>".join(link(url("version", r), r) for r in v.trained_against) or "–"
                state = '<span class="tag deprecated">deprecated</span>' if v.deprecated else ""
                rows.append([link(url("version", v.ref), f"@{v.number}"), state + " ".join(
                    f'<span class="tag alias">{e(a)}</span>' for a in v.aliases),
                    f'<code title="{e(v.digest)}">{e(v.digest[:16])}…</code>', e(human_bytes(v.size_bytes)),
                    when(v.registered_at), e(v.registered_by), lineage,
                    e(", ".join(sorted(v.metadata)) or "–")])
            out.append("<h2>Versions</h2>" + table(
                ["version", "aliases", "sha-256", "size", "registered", "by", "trained against", "metadata"],
                rows, cls="versions"))
            return "".join(out)
        return render(request, f"Policy {name}", "/ui/policies", build)

    @ui.get("/version/{ref:path}")
    def version(request: Request, ref: str) -> HTMLResponse:
        def build(_: Session) -> str:
            with store_call("ref"):
                v = store.get_version(ref)
            facts = table(["", ""], [
                ["policy", link(url("policy", v.policy.name), v.policy.name)],
                ["version", e(v.number)],
                ["sha-256", f"<code>{e(v.digest)}</code>"],
                ["size", e(f"{human_bytes(v.size_bytes)} ({v.size_bytes} bytes)")],
                ["registered", f"{when(v.registered_at)} by {e(v.registered_by)}"],
                ["aliases", e(", ".join(v.aliases) or "–")],
                ["trained against",
                 "<br>".join(link(url("version", r), r) for r in v.trained_against) or "–"],
                ["deprecated", e(f"{when(v.deprecated_at)}: {v.deprecation_reason or ''}")
                 if v.deprecated else "no"],
                ["weights", link(url("artifact", v.ref), "download (safetensors)")],
            ], cls="facts")
            curves = v.metadata.get("curves")
            drawn = charts.training_charts(curves) if isinstance(curves, dict) else []
            figures = (f'<div class="charts" id="curves">{"".join(drawn)}</div>' if drawn
                       else '<p class="muted" id="curves">this version records no training curves</p>')
            meta = {k: val for k, val in v.metadata.items() if k != "curves"}
            return (facts + "<h2>Training curves</h2>" + figures + "<h2>Metadata</h2>" + pretty_json(meta)
                    + "<h2>Network spec</h2>" + pretty_json(v.spec))
        return render(request, f"Version {ref}", "/ui/policies", build)

    @ui.get("/artifact/{ref:path}")
    def artifact(request: Request, ref: str) -> Response:
        """A version's weights, for a signed-in browser (the API's download needs a header)."""
        Session(request, auth).require("read")
        with store_call("ref"):
            v = store.get_version(ref)
            data = store.artifacts.get(v.digest)
        return Response(data, media_type="application/octet-stream", headers={
            "x-coexist-sha256": v.digest,
            "content-disposition": f'attachment; filename="{v.ref.replace("/", "_")}.safetensors"'})

    # -- moving an alias (write) --------------------------------------------------------------------

    @ui.get("/move/{name:path}")
    def confirm_move(request: Request, name: str, alias: str = "", version: str = "") -> HTMLResponse:
        def build(session: Session) -> str:
            target = _version_number(version)
            with store_call("alias"):
                pid = parse_policy_id(name)
                if not alias:
                    raise InvalidRequestError("name the alias to move", "alias")
                store.get_version(f"{pid.name}@{target}")
                current = next((a for a in store.list_aliases(pid) if a.name == alias), None)
            now = f"@{current.version} (since {when(current.updated_at)}, by {e(current.updated_by)})" \
                if current else "nowhere (the alias is new)"
            return (f'<form method="post" class="card" id="confirm-move"><p>Move alias <b>{e(alias)}</b> of '
                    f"<b>{e(pid.name)}</b> from {now} to <b>@{e(target)}</b>?</p>"
                    '<p class="muted">Compare-and-set: the move fails if someone moves it '
                    "in the meantime.</p>"
                    f'<input type="hidden" name="alias" value="{e(alias)}">'
                    f'<input type="hidden" name="version" value="{e(target)}">'
                    '<input type="hidden" name="expected_version" '
                    f'value="{e(current.version if current else 0)}">'
                    f'<input type="hidden" name="csrf" value="{e(_csrf(session.secret))}">'
                    f'<button class="danger" id="confirm">Move {e(alias)} to @{e(target)}</button> '
                    f'{link(url("policy", pid.name), "cancel")}</form>')
        return render(request, "Move an alias", "/ui/policies", build, scope="write")

    @ui.post("/move/{name:path}")
    async def move(request: Request, name: str) -> Response:
        form = await request.form()
        fields = {k: str(form.get(k, "")) for k in ("alias", "version", "expected_version", "csrf")}
        moved: list[str] = []

        def build(session: Session) -> str:
            if not hmac.compare_digest(fields["csrf"], _csrf(session.secret)):
                raise ForbiddenError("the form is stale or from another site; open the move page again",
                                     "csrf")
            target = _version_number(fields["version"])
            expected = _version_number(fields["expected_version"], allow_zero=True, field="expected_version")
            with store_call("version"):
                moved_alias = store.set_alias(name, fields["alias"], target, actor=session.actor,
                                              expected_version=expected)
            moved.append(f"moved {moved_alias.name} to @{moved_alias.version}")
            return ""
        response = render(request, "Move an alias", "/ui/policies", build, scope="write")
        if moved:
            return RedirectResponse(url("policy", name, moved=moved[0]), status_code=303)
        return response

    # -- evaluation reports and the audit trail --------------------------------------------------------

    @ui.get("/reports")
    def evaluation_reports(request: Request) -> HTMLResponse:
        chosen = request.query_params.getlist("run")

        def build(_: Session) -> str:
            found = reports.find_reports(settings.reports_dir)
            names = {r.name for r in found}
            unknown = [c for c in chosen if c not in names]
            if unknown:
                raise NotFoundError(f"no report {unknown[0]!r} under {settings.reports_dir}", "run")
            if not found:
                return (f'<p class="muted">no evaluation report under <code>{e(settings.reports_dir)}</code> '
                        "(COEXIST_REPORTS_DIR); <code>coexist evaluate</code> writes them</p>")
            shown = [r for r in found if r.name in chosen] if chosen else found[:2]
            boxes = "".join(
                f'<label><input type="checkbox" name="run" value="{e(r.name)}"'
                f'{" checked" if r in shown else ""}> {e(r.name)} <span class="muted">'
                f"({e(r.scenario.get('env', '?'))}, {e(r.scenario.get('n_agents', '?'))} agents)"
                "</span></label><br>"
                for r in found)
            picker = f'<form class="filters" method="get">{boxes}<button>Compare</button></form>'
            columns = "".join(_report_column(r) for r in shown)
            return picker + f'<div class="side-by-side">{columns}</div>'
        return render(request, "Evaluation reports", "/ui/reports", build)

    @ui.get("/reports/figure")
    def report_figure(request: Request, run: str = "", name: str = "") -> Response:
        Session(request, auth).require("read")
        path = reports.figure_path(settings.reports_dir, run, name)
        if path is None:
            raise NotFoundError(f"no figure {name!r} in report {run!r}", "name")
        return FileResponse(path, media_type="image/png")

    @ui.get("/audit")
    def audit(request: Request, subject: str = "", action: str = "", actor: str = "", page_token: str = "",
              limit: str = "100") -> HTMLResponse:
        def build(_: Session) -> str:
            size = _version_number(limit, field="limit")
            with store_call():
                events = store.audit(subject_prefix=subject or None, action=action or None,
                                     actor=actor or None, limit=size, page_token=page_token or None)
            rows = [[e(ev.id), when(ev.at), e(ev.actor), f"<code>{e(ev.action)}</code>", e(ev.subject),
                     e("" if ev.from_version is None else f"@{ev.from_version}"),
                     e("" if ev.to_version is None else f"@{ev.to_version}"),
                     f"<code>{e(orjson.dumps(jsonable(ev.details)).decode()) if ev.details else ''}</code>"]
                    for ev in events.items]
            filters = (f'<form class="filters" method="get" id="audit-filter">'
                       f'<label>subject starts with <input name="subject" value="{e(subject)}"></label>'
                       f'<label>action <input name="action" value="{e(action)}" '
                       'placeholder="alias.set"></label>'
                       f'<label>actor <input name="actor" value="{e(actor)}"></label>'
                       f'<label>per page <input name="limit" value="{e(limit)}" size="4"></label>'
                       "<button>Filter</button></form>")
            more = (link(url("audit", subject=subject, action=action, actor=actor, limit=limit,
                             page_token=events.next_token), "next page →")
                    if events.next_token else "")
            return (filters + '<p class="muted">oldest first</p>'
                    + table(["#", "at", "actor", "action", "subject", "from", "to", "details"], rows,
                            cls="audit", empty="no event matches") + more)
        return render(request, "Audit trail", "/ui/audit", build)

    # -- the live episode ------------------------------------------------------------------------------

    @ui.get("/live")
    def live_page(request: Request) -> HTMLResponse:
        def build(_: Session) -> str:
            from trainer import envs

            declared = {env.name for env in store.list_environments()}
            names = [n for n in envs.names() if n in declared]
            env_opts = "".join(f'<option{" selected" if n == "cooking" else ""}>{e(n)}</option>'
                               for n in names)
            methods = "".join(f"<option>{e(m)}</option>" for m in METHODS)
            return _LIVE.format(env_options=env_opts, methods=methods)
        return render(request, "Live episode", "/ui/live", build, script=True)

    def infer_session(request: Request) -> Session:
        session = Session(request, auth)
        session.require("infer")
        return session

    @ui.post("/api/episodes")
    async def create_episode(request: Request) -> Response:
        infer_session(request)
        body = await _json_object(request)
        n_agents, seed = body.get("n_agents", 2), body.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise InvalidRequestError("seed must be an integer from 0 to 2**32 - 1", "seed")
        goals = body.get("goals")
        if goals is not None and (not isinstance(goals, list) or not all(isinstance(g, str) for g in goals)):
            raise InvalidRequestError("goals must be a list of goal names, one per agent", "goals")
        env_name, method = body.get("env", ""), body.get("method", "entropy")
        if not isinstance(env_name, str) or not isinstance(method, str):
            raise InvalidRequestError("env and method must be strings", "env")
        # Building the world and its first frame is CPU work: keep it off the event loop.
        _, state = await run_in_threadpool(live.create, env_name, n_agents, method, goals, seed)
        return _json(state, 201)

    @ui.post("/api/episodes/{episode_id}/step")
    def step_episode(request: Request, episode_id: str) -> Response:
        infer_session(request)
        return _json(live.step(episode_id))

    @ui.get("/api/episodes/{episode_id}")
    def episode_state(request: Request, episode_id: str) -> Response:
        infer_session(request)
        episode = live.get(episode_id)
        return _json(live.state(episode, None, {}))

    @ui.delete("/api/episodes/{episode_id}")
    def close_episode(request: Request, episode_id: str) -> Response:
        infer_session(request)
        live.close(episode_id)
        return Response(status_code=204)

    return ui


def _json(value: Any, status: int = 200) -> Response:
    return Response(orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY), status_code=status,
                    media_type="application/json", headers={"cache-control": "no-store"})


async def _json_object(request: Request) -> dict[str, Any]:
    if "application/json" not in request.headers.get("content-type", ""):
        raise InvalidRequestError("send the body as application/json", "body")
    try:
        body = orjson.loads(await request.body())
    except orjson.JSONDecodeError:
        raise InvalidRequestError("the body is not valid JSON", "body") from None
    if not isinstance(body, dict):
        raise InvalidRequestError("the body must be a JSON object", "body")
    return body


def _version_number(text: str, *, allow_zero: bool = False, field: str = "version") -> int:
    if not text.strip().isdigit() or (int(text) == 0 and not allow_zero) or int(text) > 2**31:
        raise InvalidRequestError(f"{field} must be a positive whole number, got {text!r}", field)
    return int(text)


def _safe_next(target: str) -> str:
    """Only console paths: no redirect to another site after signing in."""
    return target if target.startswith("/ui") and "//" not in target and "\\" not in target else "/ui"


def _goal_tag(goal: str, kinds: set[str]) -> str:
    """A goal, marked by which of its policies the default alias serves."""
    marks = " ".join(f"served-{k}" for k in sorted(kinds & {"task", "interaction"}))
    title = ", ".join(sorted(kinds)) or "no policy served"
    return f'<span class="tag {marks}" title="{e(title)}">{e(goal)}</span>'


def _login_form(next_path: str) -> str:
    return ('<form method="post" action="/ui/login" class="card" id="login">'
            '<p>Paste an API token (<code>coexist token create NAME --scope read</code>; '
            "<code>write</code> to move aliases). It is kept in an HttpOnly cookie for this console only.</p>"
            '<label>token <input type="password" name="token" id="token" size="50" '
            'autocomplete="off"></label>'
            f'<input type="hidden" name="next" value="{e(_safe_next(next_path))}">'
            '<button class="primary" id="sign-in">Sign in</button></form>')


def _move_form(policy: str, aliases: list[Alias], versions: list[PolicyVersion], session: Session) -> str:
    if not session.allows("write"):
        return ('<div class="readonly" id="read-only">Read-only: this token lacks the <code>write</code> '
                "scope, so aliases cannot be moved from here.</div>")
    names = sorted({a.name for a in aliases} | {"production", "staging"})
    alias_opts = "".join(f"<option>{e(n)}</option>" for n in names)
    version_opts = "".join(f'<option value="{v.number}">@{v.number}{" (deprecated)" if v.deprecated else ""}'
                           "</option>" for v in versions)
    return (f'<form method="get" action="{e(url("move", policy))}" class="filters" id="move-alias">'
            f'<label>move alias <select name="alias" id="move-alias-name">{alias_opts}</select></label>'
            f'<label>to version <select name="version" id="move-alias-version">{version_opts}'
            "</select></label>"
            "<button>Review the move…</button></form>")


def _report_column(report: reports.Report) -> str:
    if report.error:
        return (f'<div class="report"><h2>{e(report.name)}</h2>'
                f'{error_body(422, "Unreadable", report.error)}</div>')
    metrics = ("focal_completed", "others_completed", "focal_reward", "team_reward")
    rows = []
    for method, stats in report.summary.items():
        if not isinstance(stats, dict):
            continue
        cells = [e(method)]
        for m in metrics:
            stat = stats.get(m)
            mean, ci = (stat.get("mean"), stat.get("ci95")) if isinstance(stat, dict) else (None, None)
            ok = isinstance(mean, int | float) and math.isfinite(mean)
            text = f"{mean:.2f}" if ok else "–"
            if ok and isinstance(ci, int | float) and math.isfinite(ci):
                text += f" ± {ci:.2f}"
            cells.append(e(text))
        cells.append(e(stats.get("episodes", "")))
        rows.append(cells)
    figures = "".join(f'<img alt="{e(f)}" src="{e(url("reports/figure", run=report.name, name=f))}">'
                      for f in report.figures)
    scenario = report.scenario
    return (f'<div class="report" data-report="{e(report.name)}"><h2>{e(report.name)}</h2>'
            f'<p class="muted">{e(scenario.get("env", "?"))}, {e(scenario.get("n_agents", "?"))} agents, '
            f'{e(len(scenario.get("combinations", []) or []))} goal combination(s)</p>'
            + table(["method", "focal completion", "others' completion", "focal reward", "team reward",
                     "episodes"], rows, empty="no summary")
            + figures + "</div>")


_LIVE = """
<div id="live" data-actions="">
<form class="filters" id="live-form" onsubmit="return false">
 <label>environment <select id="env">{env_options}</select></label>
 <label>agents <input id="n_agents" type="number" min="1" max="5" value="2" size="3"></label>
 <label>method <select id="method">{methods}</select></label>
 <label>seed <input id="seed" type="number" min="0" value="0" size="5"></label>
 <label>goals <input id="goals" placeholder="optional: one per agent, comma-separated" size="34"></label>
 <button class="primary" id="start">Start episode</button>
</form>
<div class="error" id="live-error" role="alert" hidden></div>
<div class="card">
 <button id="step" disabled>Step</button> <button id="play" disabled>Play</button>
 <button id="pause" disabled>Pause</button> <button id="close" disabled>Close</button>
 <label>every <input id="interval" type="number" value="400" min="50" size="5"> ms</label>
 step <b id="step-count">–</b> · <span id="status">no episode</span>
</div>
<div class="live">
 <div class="world"><img id="frame" alt="the grid world">
  <h2>Task weight w<sub>t</sub>: <span id="task-weight" class="mono">–</span></h2>
  <p class="muted">w<sub>t</sub> = 1 − H(π<sub>t</sub>) / log |A| at each step
   (0 at the bottom, 1 at the top)</p>
  <svg id="task-weight-history" width="300" height="60" viewBox="0 0 300 60"></svg>
 </div>
 <div>
  <h2>Agents</h2>
  <table><thead><tr><th>agent</th><th>goal</th><th>last action</th><th>return</th></tr></thead>
  <tbody id="actions"></tbody></table>
  <h2>Per-goal weights and goal probabilities</h2>
  <table><thead><tr><th>other</th><th>goal</th><th>p(goal)</th><th></th><th>weight ŵ</th><th></th></tr>
  </thead><tbody id="weights"></tbody></table>
  <p class="muted" id="no-others" hidden>no other agent: the task policy acts alone</p>
  <h2>Blended action distribution</h2>
  <table><thead><tr><th>action</th><th>probability</th></tr></thead><tbody id="probs"></tbody></table>
 </div>
</div>
"""
