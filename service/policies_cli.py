"""`coexist policies ...`: operators' registry commands, against a running service (``--url`` and
``--token``, or COEXIST_URL / COEXIST_TOKEN) or, without a URL, straight on a local store."""

from __future__ import annotations

import getpass
import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from service.errors import ServiceCallError

app = typer.Typer(help="Register, inspect and promote policies — remotely (--url, --token) or locally.",
                  no_args_is_help=True)
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON.")]


@app.callback()
def _connect(
    ctx: typer.Context,
    url: Annotated[str | None, typer.Option(envvar="COEXIST_URL", help="The service, e.g. http://host:8000")
                   ] = None,
    token: Annotated[str | None, typer.Option(envvar="COEXIST_TOKEN", help="A bearer token.")] = None,
    database_url: Annotated[str | None, typer.Option(envvar="COEXIST_DATABASE_URL")] = None,
    artifact_root: Annotated[str | None, typer.Option(envvar="COEXIST_ARTIFACT_ROOT")] = None,
) -> None:
    def open_registry() -> Any:
        if url:
            from service.registry_client import RemoteRegistry

            return RemoteRegistry(url, token)
        from policy_store.errors import StoreError
        from policy_store.store import PolicyStore
        from service.registry_client import LocalRegistry

        try:
            store = PolicyStore.open(database_url, artifact_root)
        except StoreError as exc:
            _fail(str(exc))
        actor = os.environ.get("COEXIST_USER") or os.environ.get("USER") or getpass.getuser()
        return LocalRegistry(store, actor)

    ctx.obj = open_registry


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(1)


def _run(ctx: typer.Context, call: str, *args: Any, **kwargs: Any) -> Any:
    registry = ctx.obj()
    try:
        return getattr(registry, call)(*args, **kwargs)
    except ServiceCallError as exc:
        where = f" ({exc.field})" if exc.field else ""
        _fail(f"{exc.status}: {exc.message}{where}")


def _show(value: Any) -> None:
    typer.echo(json.dumps(value, indent=2))


def _version_line(v: dict[str, Any]) -> None:
    flags = " ".join([f"[{a}]" for a in v.get("aliases", [])] + (["deprecated"] if v["deprecated"] else []))
    typer.echo(f"{v['ref']}  {v['digest'][:12]}  {v['size_bytes']:>9} B  {v['registered_by']}  "
               f"{v['registered_at'][:16]}  {flags}".rstrip())


@app.command("envs")
def envs(ctx: typer.Context, as_json: JsonOpt = False) -> None:
    """List environments."""
    items = _run(ctx, "environments")
    if as_json:
        _show(items)
        return
    for e in items:
        typer.echo(f"{e['name']}: {e['action_count']} actions, {len(e['goals'])} goals")


@app.command("list")
def list_versions(
    ctx: typer.Context,
    env: Annotated[str | None, typer.Option()] = None,
    kind: Annotated[str | None, typer.Option()] = None,
    goal: Annotated[str | None, typer.Option()] = None,
    registered_by: Annotated[str | None, typer.Option("--registered-by")] = None,
    no_deprecated: Annotated[bool, typer.Option("--no-deprecated", help="Leave deprecated versions out.")
                             ] = False,
    limit: Annotated[int, typer.Option()] = 50,
    page_token: Annotated[str | None, typer.Option("--page-token")] = None,
    as_json: JsonOpt = False,
) -> None:
    """List versions, filtered and paginated; each with its aliases."""
    page = _run(ctx, "versions", env=env, kind=kind, goal=goal, registered_by=registered_by,
                include_deprecated=False if no_deprecated else None, limit=limit, page_token=page_token)
    if as_json:
        _show(page)
        return
    for v in page["items"]:
        _version_line(v)
    if page["next_token"]:
        typer.echo(f"next page: --page-token {page['next_token']}")


@app.command()
def show(ctx: typer.Context, ref: Annotated[str, typer.Argument(help="env/kind/goal[@N|:alias]")]) -> None:
    """One version, as JSON: digest, size, who and when, lineage, aliases, metadata."""
    _show(_run(ctx, "version", ref))


@app.command()
def upload(
    ctx: typer.Context,
    env: Annotated[str, typer.Argument()],
    kind: Annotated[str, typer.Argument()],
    goal: Annotated[str, typer.Argument()] = "",
    weights: Annotated[Path, typer.Option(exists=True, dir_okay=False, help="safetensors file")
                       ] = Path("weights.safetensors"),
    spec: Annotated[Path, typer.Option(exists=True, dir_okay=False, help="JSON network spec")
                    ] = Path("spec.json"),
    metadata: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    trained_against: Annotated[list[str] | None, typer.Option("--trained-against")] = None,
    alias: Annotated[list[str] | None, typer.Option("--alias")] = None,
    idempotent: Annotated[bool, typer.Option()] = False,
) -> None:
    """Upload a new version (weights + spec + metadata)."""
    meta: dict[str, Any] = {}
    if metadata is not None:
        try:
            meta = json.loads(metadata.read_text())
        except ValueError:
            _fail(f"metadata {metadata} is not valid JSON")
    v = _run(ctx, "upload", env, kind, goal, weights, spec, metadata=meta,
             trained_against=trained_against, aliases=alias, idempotent=idempotent)
    typer.echo(f"registered {v['ref']} sha256 {v['digest']}")


@app.command()
def download(ctx: typer.Context, ref: Annotated[str, typer.Argument()],
             out: Annotated[Path, typer.Option(help="Where to write the safetensors file.")]) -> None:
    """Download a version's weights."""
    data = _run(ctx, "download", ref)
    out.write_bytes(data)
    typer.echo(f"wrote {len(data)} bytes to {out}")


@app.command()
def deprecate(ctx: typer.Context, ref: Annotated[str, typer.Argument(help="env/kind/goal@N")],
              reason: Annotated[str, typer.Option()] = "") -> None:
    """Deprecate a version (aliases stop resolving to it)."""
    v = _run(ctx, "deprecate", ref, reason)
    typer.echo(f"deprecated {v['ref']}")


@app.command()
def promote(
    ctx: typer.Context,
    policy: Annotated[str, typer.Argument(help="env/kind/goal")],
    alias: Annotated[str, typer.Argument(help="e.g. production")],
    version: Annotated[int, typer.Argument()],
    expect: Annotated[int | None, typer.Option(help="Compare-and-set: the version it points at now "
                                                    "(0: absent).")] = None,
) -> None:
    """Point an alias at a version (set, move, or roll back)."""
    a = _run(ctx, "set_alias", policy, alias, version, expect)
    typer.echo(f"{policy}:{a['name']} -> {a['version']}")


@app.command("unalias")
def unalias(ctx: typer.Context, policy: Annotated[str, typer.Argument()],
            alias: Annotated[str, typer.Argument()],
            expect: Annotated[int | None, typer.Option()] = None) -> None:
    """Delete an alias."""
    _run(ctx, "delete_alias", policy, alias, expect)
    typer.echo(f"deleted {policy}:{alias}")


@app.command()
def history(ctx: typer.Context, policy: Annotated[str, typer.Argument()],
            alias: Annotated[str, typer.Argument()], as_json: JsonOpt = False) -> None:
    """Every move of an alias, and every rejected attempt."""
    items = _run(ctx, "alias_history", policy, alias)
    if as_json:
        _show(items)
        return
    for e in items:
        typer.echo(f"{e['at'][:19]}  {e['actor']:<16} {e['action']:<20} {e['from_version'] or 'none'} "
                   f"-> {e['to_version'] or 'none'}")


@app.command()
def audit(ctx: typer.Context,
          subject: Annotated[str | None, typer.Option()] = None,
          action: Annotated[str | None, typer.Option()] = None,
          actor: Annotated[str | None, typer.Option()] = None,
          limit: Annotated[int, typer.Option()] = 100, as_json: JsonOpt = False) -> None:
    """The audit trail."""
    page = _run(ctx, "audit", subject=subject, action=action, actor=actor, limit=limit)
    if as_json:
        _show(page)
        return
    for e in page["items"]:
        typer.echo(f"{e['at'][:19]}  {e['actor']:<16} {e['action']:<20} {e['subject']}")
