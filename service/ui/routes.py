"""The console's routes: server-rendered pages under /ui, and small JSON endpoints for the live episode.

Authentication is the API's: a bearer token with scopes, checked by the same
:class:`service.auth.Authenticator`. A browser signs in once; the token then travels in an HttpOnly,
SameSite=Strict cookie (``Authorization: Bearer`` works too). Pages need ``read``, moving an alias
``write`` (with a compare-and-set and a confirmation step), the live episode ``infer`` when the
service requires it.

Each page route gathers its data (:mod:`service.ui.views`) and renders its template
(``templates/``, :mod:`service.ui.templating`); a service error is rendered as an error page.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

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
from service.ui import assets, reports, views
from service.ui.episodes import LiveEpisodes
from service.ui.templating import render, url

COOKIE = "coexist_console"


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

    def guarded(request: Request, active: str, act: Callable[[Session], Response], *,
                scope: str = "read") -> Response:
        """``act`` for a session holding ``scope``; refusals and service errors as pages (never a 500)."""
        session = Session(request, auth)
        try:
            session.require(scope)
            return act(session)
        except UnauthorizedError as exc:
            refused = {"status": 401, "title": "Unauthorized", "message": exc.message, "field": None}
            return _login_page(request.url.path, refused, 401)
        except ServiceError as exc:
            with contextlib.suppress(ServiceError):
                session.require("read")  # to say who is signed in on the error page
            return _error_page(exc, session.name, active)
        except StoreError as exc:
            return _error_page(from_store_error(exc), session.name, active)

    def page(request: Request, template: str, title: str, active: str,
             gather: Callable[[Session], dict[str, Any]], *, scope: str = "read") -> Response:
        """The page ``template`` with the context ``gather`` returns, under the navigation."""
        def act(session: Session) -> Response:
            return _html(render(template, title=title, who=session.name, active=active, **gather(session)))
        return guarded(request, active, act, scope=scope)

    # -- sign-in ------------------------------------------------------------------------------

    @ui.get("/login")
    def login_page(next: str = "/ui") -> HTMLResponse:
        return _login_page(next)

    @ui.post("/login")
    async def login(request: Request) -> Response:
        form = await request.form()
        secret = str(form.get("token", "")).strip()
        target = _safe_next(str(form.get("next", "/ui")))
        try:
            auth.check(f"Bearer {secret}", "read")
        except ServiceError as exc:
            return _login_page(target, _problem(exc, field="token"), exc.status)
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
    def environments(request: Request) -> Response:
        return page(request, "environments.html", "Environments and goals", "/ui",
                    lambda _: views.environments(store, engine.settings.default_alias))

    @ui.get("/policies")
    def policies(request: Request, env: str | None = None, kind: str | None = None) -> Response:
        return page(request, "policies.html", "Policies", "/ui/policies",
                    lambda _: views.policies(store, env, kind))

    @ui.get("/policy/{name:path}")
    def policy(request: Request, name: str, moved: str | None = None) -> Response:
        return page(request, "policy.html", f"Policy {name}", "/ui/policies",
                    lambda session: views.policy(store, name, moved=moved, can_write=session.allows("write")))

    @ui.get("/version/{ref:path}")
    def version(request: Request, ref: str) -> Response:
        return page(request, "version.html", f"Version {ref}", "/ui/policies",
                    lambda _: views.version(store, ref))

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
    def confirm_move(request: Request, name: str, alias: str = "", version: str = "") -> Response:
        return page(request, "confirm_move.html", "Move an alias", "/ui/policies",
                    lambda session: views.confirm_move(store, name, alias, version, _csrf(session.secret)),
                    scope="write")

    @ui.post("/move/{name:path}")
    async def move(request: Request, name: str) -> Response:
        form = await request.form()
        fields = {k: str(form.get(k, "")) for k in ("alias", "version", "expected_version", "csrf")}

        def act(session: Session) -> Response:
            moved = _move_alias(store, name, fields, session)
            return RedirectResponse(url("policy", name, moved=moved), status_code=303)
        return guarded(request, "/ui/policies", act, scope="write")

    # -- evaluation reports and the audit trail --------------------------------------------------------

    @ui.get("/reports")
    def evaluation_reports(request: Request) -> Response:
        chosen = request.query_params.getlist("run")
        return page(request, "reports.html", "Evaluation reports", "/ui/reports",
                    lambda _: views.evaluation_reports(settings.reports_dir, chosen))

    @ui.get("/reports/figure")
    def report_figure(request: Request, run: str = "", name: str = "") -> Response:
        Session(request, auth).require("read")
        path = reports.figure_path(settings.reports_dir, run, name)
        if path is None:
            raise NotFoundError(f"no figure {name!r} in report {run!r}", "name")
        return FileResponse(path, media_type="image/png")

    @ui.get("/audit")
    def audit(request: Request, subject: str = "", action: str = "", actor: str = "", page_token: str = "",
              limit: str = "100") -> Response:
        return page(request, "audit.html", "Audit trail", "/ui/audit",
                    lambda _: views.audit(store, subject=subject, action=action, actor=actor,
                                          page_token=page_token, limit=limit))

    # -- the live episode ------------------------------------------------------------------------------

    @ui.get("/live")
    def live_page(request: Request) -> Response:
        return page(request, "live.html", "Live episode", "/ui/live", lambda _: views.live(store))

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


def _safe_next(target: str) -> str:
    """Only console paths: no redirect to another site after signing in."""
    return target if target.startswith("/ui") and "//" not in target and "\\" not in target else "/ui"


def _problem(exc: ServiceError, field: str | None = None) -> dict[str, Any]:
    """What an error box shows of ``exc`` (``field`` instead of its own, when given)."""
    return {"status": exc.status, "title": exc.title, "message": exc.message, "field": field or exc.field}


def _login_page(next_path: str, error: dict[str, Any] | None = None, status: int = 200) -> HTMLResponse:
    return _html(render("login.html", title="Sign in", who=None, active="", next=_safe_next(next_path),
                        error=error), status)


def _error_page(exc: ServiceError, who: str | None, active: str) -> HTMLResponse:
    return _html(render("error.html", title=exc.title, who=who, active=active, error=_problem(exc)),
                 exc.status)


def _move_alias(store: PolicyStore, name: str, fields: dict[str, str], session: Session) -> str:
    """Move an alias as the confirmation form asks (its csrf field checked, compare-and-set); what moved."""
    if not hmac.compare_digest(fields["csrf"], _csrf(session.secret)):
        raise ForbiddenError("the form is stale or from another site; open the move page again", "csrf")
    target = views.whole_number(fields["version"])
    expected = views.whole_number(fields["expected_version"], allow_zero=True, field="expected_version")
    with store_call("version"):
        moved = store.set_alias(name, fields["alias"], target, actor=session.actor, expected_version=expected)
    return f"moved {moved.name} to @{moved.version}"
