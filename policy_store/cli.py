"""`coexist store ...`."""

from __future__ import annotations

import typer

app = typer.Typer(help="The policy store: migrate, list, register, alias, verify.", no_args_is_help=True)
