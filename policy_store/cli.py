"""`coexist store ...`: administering a store on this machine (a local store, by URL).

The division between the operator commands: ``coexist store`` is what only the machine that holds
the store does — migrate its schema, verify its artifacts, export and import zoos, register
environments — and ``coexist policies`` (``service/policies_cli.py``) is the everyday work on
policies, the same on a local store or, with ``--url``, on a service. The store's own spellings of
the policy commands (list, show, register, alias, deprecate, audit) still work for this release,
with a deprecation warning naming the ``coexist policies`` command.
"""

from __future__ import annotations

import getpass
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from policy_store.entities import jsonable
from policy_store.extras import missing_extra_message

if TYPE_CHECKING:
    from policy_store.store import PolicyStore

app = typer.Typer(
    help="Administer a store on this machine: migrate, verify, export and import zoos, environments. "
         "Policies (list, upload, promote, deprecate, audit) are `coexist policies`.",
    no_args_is_help=True,
)
envs_app = typer.Typer(help="Environments: list (default) or register.")
alias_app = typer.Typer(help="Aliases of a policy (deprecated: `coexist policies promote|unalias|show`).",
                        no_args_is_help=True)
app.add_typer(envs_app, name="envs")
app.add_typer(alias_app, name="alias")

def _replaced_by(old: str, new: str) -> None:
    """Say, on stderr, that ``coexist store OLD`` is deprecated in favour of ``coexist NEW``."""
    typer.echo(f"warning: `coexist store {old}` is deprecated and goes in the next release: use "
               f"`coexist {new}`, the same on this store or, with --url, on a service", err=True)


DatabaseOpt = Annotated[
    str | None,
    typer.Option("--database-url", envvar="COEXIST_DATABASE_URL",
                 help="SQLAlchemy URL of the index (default: SQLite in the user data dir)."),
]
ArtifactOpt = Annotated[
    str | None,
    typer.Option("--artifact-root", envvar="COEXIST_ARTIFACT_ROOT",
                 help="Directory of the content-addressed artifacts."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")]
ActorOpt = Annotated[
    str | None,
    typer.Option("--by", envvar="COEXIST_USER", help="Who makes the change (default: $USER)."),
]


def _actor(by: str | None) -> str:
    return by or os.environ.get("USER") or getpass.getuser()


def _fail(message: str, code: int = 1) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


@contextmanager
def _store(database_url: str | None, artifact_root: str | None, check: bool = True
           ) -> Iterator[PolicyStore]:
    """Open the store; every domain error becomes a one-line message and a non-zero exit."""
    from policy_store.errors import StoreError
    from policy_store.store import PolicyStore

    store = None
    try:
        store = PolicyStore.open(database_url, artifact_root, check_schema=check)
        yield store
    except StoreError as exc:
        _fail(str(exc))
    finally:
        if store is not None:
            store.close()


def _print_json(value: Any) -> None:
    typer.echo(json.dumps(jsonable(value), indent=2))


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        _fail(f"cannot read {what} {path}: {exc.strerror}")
    except json.JSONDecodeError as exc:
        _fail(f"{what} {path} is not valid JSON: {exc}")


@app.command()
def upgrade(database_url: DatabaseOpt = None, artifact_root: ArtifactOpt = None) -> None:
    """Create or migrate the store's schema to this version of coexist."""
    with _store(database_url, artifact_root, check=False) as store:
        before, after = store.upgrade()
        typer.echo(f"{store.url}: schema {before or 'empty'} -> {after}")


@envs_app.callback(invoke_without_command=True)
def envs(
    ctx: typer.Context,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """List the registered environments."""
    if ctx.invoked_subcommand is not None:
        return
    with _store(database_url, artifact_root) as store:
        items = store.list_environments()
        if as_json:
            _print_json(items)
            return
        for e in items:
            shapes = " ".join(f"{k}={list(v)}" for k, v in e.observation_shapes.items())
            typer.echo(f"{e.name}: {e.action_count} actions, {len(e.goals)} goals, {shapes}")


@envs_app.command("register")
def envs_register(
    name: Annotated[str | None, typer.Argument(
        help="An installed environment (cooking, ..., or a plugin's), or module:factory.")] = None,
    from_json: Annotated[Path | None, typer.Option(
        "--from-json", help="A JSON file: name, observation_shapes, action_count, goals, options."
    )] = None,
    all_builtin: Annotated[bool, typer.Option("--all", help="Register every installed environment.")] = False,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Register an environment: an installed one by name (or module:factory), or any from a JSON
    declaration."""
    decls: list[dict[str, Any]] = []
    if from_json is not None:
        decl = _read_json(from_json, "environment declaration")
        if not isinstance(decl, dict) or "name" not in decl:
            _fail("the environment declaration must be an object with a name")
        decls.append(decl)
    else:
        from trainer import envs as builtin

        wanted = list(builtin.names()) if all_builtin else [name] if name else []
        if not wanted:
            _fail("name an installed environment, or pass --all or --from-json")
        for env_name in wanted:
            try:
                from trainer.env_check import registrable_spec

                decls.append(registrable_spec(env_name))
            except ModuleNotFoundError as exc:
                message = missing_extra_message(exc)
                _fail(f"{message}; or declare it with --from-json" if message else str(exc))
            except (ValueError, ImportError) as exc:  # unknown, or breaks the contract
                _fail(str(exc))
    with _store(database_url, artifact_root) as store:
        for d in decls:
            env = store.register_environment(
                d["name"], d.get("observation_shapes", {}), d.get("action_count", 0),
                d.get("goals", []), d.get("options", {}), actor=_actor(by),
            )
            typer.echo(f"registered environment {env.name} ({len(env.goals)} goals)")


@app.command("list")
def list_versions(
    env: Annotated[str | None, typer.Option(help="Only this environment.")] = None,
    kind: Annotated[str | None, typer.Option(help="task | interaction | goal_inference | joint")
                    ] = None,
    goal: Annotated[str | None, typer.Option(help="Only this goal.")] = None,
    registered_by: Annotated[str | None, typer.Option("--registered-by")] = None,
    no_deprecated: Annotated[bool, typer.Option("--no-deprecated")] = False,
    limit: Annotated[int, typer.Option(help="Versions per page.")] = 50,
    page_token: Annotated[str | None, typer.Option("--page-token")] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Deprecated, use `coexist policies list`: list versions."""
    _replaced_by("list", "policies list")
    with _store(database_url, artifact_root) as store:
        page = store.list_versions(env=env, kind=kind, goal=goal, registered_by=registered_by,
                                   include_deprecated=not no_deprecated, limit=limit,
                                   page_token=page_token)
        if as_json:
            _print_json({"items": page.items, "next_token": page.next_token})
            return
        for v in page.items:
            flags = [f"[{a}]" for a in v.aliases] + (["deprecated"] if v.deprecated else [])
            typer.echo(f"{v.ref}  {v.digest[:12]}  {v.size_bytes:>9} B  {v.registered_by}  "
                       f"{v.registered_at:%Y-%m-%d %H:%M}  {' '.join(flags)}".rstrip())
        if page.next_token:
            typer.echo(f"next page: --page-token {page.next_token}")


@app.command()
def show(
    ref: Annotated[str, typer.Argument(help="env/kind/goal[@N|:alias] (latest when bare).")],
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Deprecated, use `coexist policies show`: show one version."""
    _replaced_by("show", "policies show")
    with _store(database_url, artifact_root) as store:
        v = store.get_version(ref)
        if as_json:
            _print_json(v)
            return
        typer.echo(f"{v.ref}")
        typer.echo(f"  sha256       {v.digest}")
        typer.echo(f"  size         {v.size_bytes} bytes")
        typer.echo(f"  registered   {v.registered_at.isoformat()} by {v.registered_by}")
        typer.echo(f"  aliases      {', '.join(v.aliases) or '-'}")
        typer.echo(f"  lineage      {', '.join(v.trained_against) or '-'}")
        if v.deprecated:
            typer.echo(f"  deprecated   {v.deprecated_at} {v.deprecation_reason or ''}".rstrip())
        typer.echo(f"  spec         {json.dumps(v.spec)}")
        typer.echo(f"  metadata     {json.dumps(jsonable(v.metadata))[:2000]}")


@app.command()
def register(
    env: Annotated[str, typer.Argument(help="Environment name.")],
    kind: Annotated[str, typer.Argument(help="task | interaction | goal_inference | joint")],
    goal: Annotated[str, typer.Argument(help="Goal ('' for goal_inference; a+b for joint).")] = "",
    weights: Annotated[Path, typer.Option(help="safetensors weights file.")] = Path("weights"),
    spec: Annotated[Path, typer.Option(help="JSON network spec (docs/artifact-format.md).")
                    ] = Path("spec.json"),
    metadata: Annotated[Path | None, typer.Option(help="JSON metadata file.")] = None,
    trained_against: Annotated[list[str] | None, typer.Option(
        "--trained-against", help="Lineage: env/kind/goal@N (repeatable).")] = None,
    alias: Annotated[list[str] | None, typer.Option(
        "--alias", help="Point this alias at the new version (repeatable).")] = None,
    idempotent: Annotated[bool, typer.Option(
        help="Return the existing version when the same weights and spec are registered.")
    ] = False,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Deprecated, use `coexist policies upload`: register a version."""
    _replaced_by("register", "policies upload")
    try:
        data = weights.read_bytes()
    except OSError as exc:
        _fail(f"cannot read weights {weights}: {exc.strerror}")
    spec_obj = _read_json(spec, "spec")
    meta = _read_json(metadata, "metadata") if metadata is not None else {}
    if not isinstance(meta, dict):
        _fail("metadata must be a JSON object")
    with _store(database_url, artifact_root) as store:
        v = store.register(env, kind, goal, data, spec_obj, actor=_actor(by), metadata=meta,
                           trained_against=trained_against or (), aliases=alias or (),
                           idempotent=idempotent)
        typer.echo(f"registered {v.ref} sha256 {v.digest}")


@alias_app.command("set")
def alias_set(
    policy: Annotated[str, typer.Argument(help="env/kind/goal")],
    name: Annotated[str, typer.Argument(help="Alias, e.g. production.")],
    version: Annotated[int, typer.Argument(help="Version number to point at.")],
    expect: Annotated[int | None, typer.Option(
        help="Compare-and-set: only if the alias points at this version now (0: absent).")
    ] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Deprecated, use `coexist policies promote`: set or move an alias."""
    _replaced_by("alias set", "policies promote")
    with _store(database_url, artifact_root) as store:
        a = store.set_alias(policy, name, version, actor=_actor(by), expected_version=expect)
        typer.echo(f"{a.policy.name}:{a.name} -> {a.version}")


@alias_app.command("delete")
def alias_delete(
    policy: Annotated[str, typer.Argument(help="env/kind/goal")],
    name: Annotated[str, typer.Argument(help="Alias.")],
    expect: Annotated[int | None, typer.Option(help="Compare-and-set on the current version.")
                      ] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Deprecated, use `coexist policies unalias`: delete an alias."""
    _replaced_by("alias delete", "policies unalias")
    with _store(database_url, artifact_root) as store:
        store.delete_alias(policy, name, actor=_actor(by), expected_version=expect)
        typer.echo(f"deleted {policy}:{name}")


@alias_app.command("resolve")
def alias_resolve(
    policy: Annotated[str, typer.Argument(help="env/kind/goal")],
    name: Annotated[str, typer.Argument(help="Alias.")],
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
) -> None:
    """Deprecated, use `coexist policies show POLICY:ALIAS`: resolve an alias."""
    _replaced_by("alias resolve", "policies show POLICY:ALIAS")
    with _store(database_url, artifact_root) as store:
        typer.echo(store.resolve(policy, name).ref)


@alias_app.command("list")
def alias_list(
    policy: Annotated[str | None, typer.Argument(help="env/kind/goal (default: all).")] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Deprecated, use `coexist policies list`: list aliases."""
    _replaced_by("alias list", "policies list --env E --kind K --goal G")
    with _store(database_url, artifact_root) as store:
        items = store.list_aliases(policy)
        if as_json:
            _print_json(items)
            return
        for a in items:
            typer.echo(f"{a.policy.name}:{a.name} -> {a.version}  "
                       f"({a.updated_by}, {a.updated_at:%Y-%m-%d %H:%M:%S})")


@app.command()
def deprecate(
    ref: Annotated[str, typer.Argument(help="env/kind/goal@N")],
    reason: Annotated[str, typer.Option(help="Why, for the audit trail.")] = "",
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Deprecated, use `coexist policies deprecate`: deprecate a version."""
    _replaced_by("deprecate", "policies deprecate")
    with _store(database_url, artifact_root) as store:
        v = store.deprecate(ref, actor=_actor(by), reason=reason)
        typer.echo(f"deprecated {v.ref}")
        if v.aliases:
            typer.echo(f"warning: aliases {', '.join(v.aliases)} now point at a deprecated "
                       "version and will not resolve until moved", err=True)


@app.command()
def verify(
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Re-hash every artifact and re-check it against its spec; exit 1 on any mismatch."""
    with _store(database_url, artifact_root) as store:
        report = store.verify()
    if as_json:
        _print_json({"checked": report.checked, "ok": report.ok,
                     "problems": [{"version": r, "problem": p} for r, p in report.problems],
                     "orphans": list(report.orphans)})
    else:
        for ref, problem in report.problems:
            typer.echo(f"FAIL {ref}: {problem}")
        typer.echo(f"checked {report.checked} versions: {len(report.problems)} problem(s), "
                   f"{len(report.orphans)} unreferenced blob(s)")
    if not report.ok:
        raise typer.Exit(1)


@app.command()
def audit(
    subject: Annotated[str | None, typer.Option(help="Subject prefix, e.g. cooking/task.")] = None,
    action: Annotated[str | None, typer.Option(help="e.g. alias.set")] = None,
    actor: Annotated[str | None, typer.Option(help="Who.")] = None,
    limit: Annotated[int, typer.Option()] = 100,
    page_token: Annotated[str | None, typer.Option("--page-token")] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Deprecated, use `coexist policies audit`: the audit trail."""
    _replaced_by("audit", "policies audit")
    with _store(database_url, artifact_root) as store:
        page = store.audit(subject_prefix=subject, action=action, actor=actor, limit=limit,
                           page_token=page_token)
    if as_json:
        _print_json({"items": page.items, "next_token": page.next_token})
        return
    for e in page.items:
        move = ""
        if e.action.startswith("alias."):
            move = f"  {e.from_version or 'none'} -> {e.to_version or 'none'}"
        typer.echo(f"{e.at:%Y-%m-%d %H:%M:%S} {e.actor:<12} {e.action:<20} {e.subject}{move}")
    if page.next_token:
        typer.echo(f"next page: --page-token {page.next_token}")



token_app = typer.Typer(help="API tokens: create (shown once), list, revoke.", no_args_is_help=True)


@token_app.command("create")
def token_create(
    name: Annotated[str, typer.Argument(help="A name for the token (who or what uses it).")],
    scope: Annotated[list[str], typer.Option("--scope", help="infer | read | write | admin (repeatable).")],
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Create a token; its secret is printed once and never stored."""
    with _store(database_url, artifact_root) as store:
        token, secret = store.create_token(name, scope, actor=_actor(by))
    typer.echo(secret)
    typer.echo(f"token {token.name} with scopes {', '.join(token.scopes)}: the secret above is shown "
               "only now", err=True)


@token_app.command("list")
def token_list(database_url: DatabaseOpt = None, artifact_root: ArtifactOpt = None,
               as_json: JsonOpt = False) -> None:
    """List tokens (never their secrets)."""
    with _store(database_url, artifact_root) as store:
        tokens = store.list_tokens()
    if as_json:
        _print_json(tokens)
        return
    for t in tokens:
        state = "revoked" if t.revoked else "active"
        typer.echo(f"{t.name:<20} {','.join(t.scopes):<24} {state:<8} {t.created_by} "
                   f"{t.created_at:%Y-%m-%d %H:%M}")


@token_app.command("revoke")
def token_revoke(name: Annotated[str, typer.Argument(help="The token's name.")],
                 database_url: DatabaseOpt = None, artifact_root: ArtifactOpt = None,
                 by: ActorOpt = None) -> None:
    """Revoke a token: it stops working at once."""
    with _store(database_url, artifact_root) as store:
        store.revoke_token(name, actor=_actor(by))
    typer.echo(f"revoked {name}")


@app.command("export")
def export_cmd(
    out: Annotated[Path, typer.Argument(help="Directory to write the zoo to.")],
    env: Annotated[list[str] | None, typer.Option("--env", help="Only these environments.")] = None,
    alias: Annotated[list[str] | None, typer.Option(
        "--alias", help="Export the versions this alias points at (default: production); a glob "
        "('seed-*') exports every matching alias's; repeatable.")] = None,
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
) -> None:
    """Export a zoo: the aliased versions (and their lineage) with a manifest of digests."""
    from policy_store.zoo import export_zoo

    with _store(database_url, artifact_root) as store:
        manifest = export_zoo(store, out, envs=env, alias=alias or ["production"])
    size = sum(v["size_bytes"] for v in manifest["versions"])
    typer.echo(f"exported {len(manifest['versions'])} versions ({size / 2**20:.1f} MiB) to {out}")


@app.command("import")
def import_cmd(
    source: Annotated[Path, typer.Argument(help="A zoo directory (with manifest.json).")],
    database_url: DatabaseOpt = None,
    artifact_root: ArtifactOpt = None,
    by: ActorOpt = None,
) -> None:
    """Import a zoo into this store (verified first; importing twice changes nothing)."""
    from policy_store.zoo import import_zoo

    with _store(database_url, artifact_root) as store:
        report = import_zoo(store, source, actor=_actor(by))
    typer.echo(f"imported {len(report.mapping)} versions ({report.new} new) and "
               f"{report.environments} environments from {source}")
