"""`coexist env ...`: list, describe and render the environments."""

from __future__ import annotations

import json

import typer

env_app = typer.Typer(help="The paper's environments: list, describe, render episodes.", no_args_is_help=True)


@env_app.command("list")
def list_envs() -> None:
    """List the environments and their declared interface (views, actions, goals)."""
    from trainer import envs

    for name in envs.names():
        spec = envs.make(name).spec()
        typer.echo(json.dumps(spec.as_dict()))
