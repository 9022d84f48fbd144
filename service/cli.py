"""The `coexist` command: one Typer app that mounts each package's commands.

Heavy imports (torch, the environments) happen inside commands, so `coexist --help` stays fast.
"""

from __future__ import annotations

import typer

from policy_store.cli import app as store_app
from trainer.cli import env_app

app = typer.Typer(
    name="coexist",
    help="Policies that coexist: a policy store, a trainer and an entropy-blending inference service.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(store_app, name="store")
app.add_typer(env_app, name="env")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
