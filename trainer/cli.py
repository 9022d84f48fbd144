"""`coexist env ...`: list, describe and render the environments."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer

env_app = typer.Typer(
    help="The paper's environments: list, describe, render episodes.", no_args_is_help=True
)

_OPTION_HELP = (
    "An environment option as KEY=VALUE, repeatable; VALUE is read as JSON when it parses "
    '(20, 0.5, true, ["a0","b3"]) and as a string otherwise.'
)


@env_app.command("list")
def list_envs() -> None:
    """List the environments and their declared interface (views, actions, goals)."""
    from trainer import envs

    for name in envs.names():
        spec = envs.make(name).spec()
        typer.echo(json.dumps(spec.as_dict()))


@env_app.command("show")
def show_env(
    name: str = typer.Argument(..., help="Environment name (see `coexist env list`)."),
    agents: int | None = typer.Option(None, "--agents", help="Number of agents."),
    seed: int = typer.Option(0, "--seed", help="Seed of the episode whose start is shown."),
    option: list[str] = typer.Option([], "--option", "-o", help=_OPTION_HELP),
) -> None:
    """Print an environment's spec (views, actions, goals, options) and a text rendering."""
    from trainer import envs
    from trainer.envs.record import AGENT_COUNT_OPTION

    with _clean_errors():
        options = parse_options(option)
        if agents is not None:
            options[AGENT_COUNT_OPTION] = agents
        env = envs.make(name, **options)
        typer.echo(json.dumps(env.spec().as_dict(), indent=2))
        if "ansi" not in env.metadata.get("render_modes", ()):
            typer.echo(f"({name} has no text rendering)")
            return
        text_env = envs.make(name, render_mode="ansi", **options)
        text_env.reset(seed=seed)
        typer.echo(f"\nstart of the episode with seed {seed}:")
        typer.echo(text_env.render())


@env_app.command("render")
def render_env(
    name: str = typer.Argument(..., help="Environment name (see `coexist env list`)."),
    out: Path = typer.Option(..., "--out", help="Output file: .gif (animation) or .png (strip)."),
    agents: int | None = typer.Option(None, "--agents", help="Number of agents."),
    steps: int = typer.Option(50, "--steps", help="Steps to record (fewer if the episode ends)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the episode and the random actions."),
    fps: int = typer.Option(10, "--fps", help="GIF frames per second."),
    option: list[str] = typer.Option([], "--option", "-o", help=_OPTION_HELP),
) -> None:
    """Write an episode with random actions as an animated GIF or a PNG strip."""
    from trainer.envs.record import check_output_path, record_episode

    with _clean_errors():
        check_output_path(out)  # before any work: a wrong extension fails at once
        recording = record_episode(
            name,
            out,
            agents=agents,
            steps=steps,
            seed=seed,
            options=parse_options(option),
            fps=fps,
        )
        totals = ", ".join(f"{a} {r:.3f}" for a, r in recording.rewards.items())
        typer.echo(
            f"wrote {recording.path} ({recording.frames} frames, {recording.steps} steps; "
            f"rewards: {totals})"
        )


def parse_options(pairs: list[str]) -> dict[str, Any]:
    """``["max_steps=20", "goals=[\\"a0\\"]"]`` → ``{"max_steps": 20, "goals": ["a0"]}``."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"bad --option {pair!r}: expected KEY=VALUE")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        options[key.strip()] = value
    return options


@contextmanager
def _clean_errors() -> Iterator[None]:
    """Bad input (names, options, paths) → one line on stderr and exit code 2, no traceback."""
    try:
        yield
    except (ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
