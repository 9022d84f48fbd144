"""`coexist evaluate`: the paper's comparison of methods, as a command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def evaluate_command(
    env: Annotated[str, typer.Argument(
        help="cooking | particle | foraging, an installed plugin's name, or module:factory")],
    agents: Annotated[int, typer.Option(help="Agents present (agent_0 is the focal agent).")] = 2,
    combination: Annotated[list[str] | None, typer.Option(
        "--combination", "-c", help="Goals of agent_0, agent_1, ... comma-separated (repeatable).")] = None,
    methods: Annotated[str, typer.Option(
        help="Comma-separated: entropy, equal, task, perfect_gi, joint, gpl.")
    ] = "entropy,equal,task,perfect_gi",
    episodes: Annotated[int, typer.Option(help="Episodes per combination per seed.")] = 20,
    seeds: Annotated[str, typer.Option(help="Evaluation seeds, comma-separated.")] = "0,1,2,3,4",
    via: Annotated[str, typer.Option(help="inprocess | rest | grpc")] = "inprocess",
    url: Annotated[str | None, typer.Option(help="REST base URL or gRPC host:port for --via.")] = None,
    token: Annotated[str | None, typer.Option(envvar="COEXIST_TOKEN", help="An infer token.")] = None,
    alias: Annotated[str, typer.Option()] = "production",
    scenario: Annotated[str | None, typer.Option(help="cooking only: task | interaction (default).")] = None,
    env_option: Annotated[list[str] | None, typer.Option(
        "--env-option", "-o", help="KEY=VALUE (JSON value), repeatable: an env option for every "
        "episode. Unset, the options the task policies were trained with apply.")] = None,
    out: Annotated[Path, typer.Option(help="Where results.json, the figures and report.md go.")
                   ] = Path("runs/evaluate"),
    database_url: Annotated[str | None, typer.Option(envvar="COEXIST_DATABASE_URL")] = None,
    artifact_root: Annotated[str | None, typer.Option(envvar="COEXIST_ARTIFACT_ROOT")] = None,
) -> None:
    """Run episodes in lockstep for each method and write a JSON file, PNG figures and a report."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from policy_store.errors import StoreError
    from policy_store.store import PolicyStore
    from service.errors import ServiceCallError
    from trainer import evaluate as ev
    from trainer.cli import parse_options

    if not combination:
        typer.echo("error: give at least one --combination (e.g. -c a0,e4)", err=True)
        raise typer.Exit(2)
    try:
        seed_list = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        typer.echo(f"error: --seeds must be integers, got {seeds!r}", err=True)
        raise typer.Exit(2) from None
    from trainer import envs

    try:
        env = envs.resolve(env)  # module:factory: the store knows it by its spec's name
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    options: dict[str, object] = {}
    if env == "cooking":
        options["scenario"] = scenario or "interaction"
    try:
        options |= parse_options(env_option or [], "--env-option")
        sc = ev.Scenario(env, agents, tuple(tuple(c.split(",")) for c in combination), options)
        store = PolicyStore.open(database_url, artifact_root)
    except (ValueError, StoreError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    try:
        sc = ev.trained_world(store, sc, alias)
    except ValueError as exc:
        store.close()
        typer.echo(f"error: {exc} (here: --env-option KEY=VALUE)", err=True)
        raise typer.Exit(2) from None
    if via == "inprocess":
        step = ev.in_process(store)
    elif via in ("rest", "grpc") and url:
        step = ev.over_rest(url, token) if via == "rest" else ev.over_grpc(url, token)
    else:
        typer.echo("error: --via is inprocess, or rest/grpc with --url", err=True)
        raise typer.Exit(2)
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn()) as bar:
            task = bar.add_task("evaluating", total=None)

            def progress(method: str, done: int, total: int) -> None:
                bar.update(task, description=f"evaluating ({method})", completed=done, total=total)

            results, seconds = ev.timed_evaluate(store, sc, methods=method_list, episodes=episodes,
                                                 seeds=seed_list, step=step, alias=alias, progress=progress)
    except (ValueError, StoreError, ServiceCallError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        store.close()
    ev.write_report(out, sc, results, extra={"via": via, "wall_seconds": seconds})
    typer.echo(f"{len(results)} episodes in {seconds:.1f} s; report in {out / 'report.md'}")


def results_command(
    zoo: Annotated[Path, typer.Option(help="A zoo directory (coexist store export).")] = Path("zoo"),
    out: Annotated[Path, typer.Option(help="The Markdown report; figures go beside it.")
                   ] = Path("docs/results.md"),
    episodes: Annotated[int, typer.Option(help="Episodes per combination per seed.")] = 20,
    seeds: Annotated[str, typer.Option(help="Evaluation seeds.")] = "0,1,2,3,4",
    env: Annotated[list[str] | None, typer.Option("--env", help="Only these environments.")] = None,
) -> None:
    """Regenerate the paper's findings from a zoo (docs/results.md)."""
    from policy_store.errors import StoreError
    from trainer.results import generate

    try:
        findings = generate(zoo, out, episodes=episodes, seeds=tuple(int(s) for s in seeds.split(",")),
                            environments=tuple(env) if env else None)
    except (ValueError, StoreError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    held = sum(f.holds is True for f in findings)
    typer.echo(f"{held} of {len(findings)} findings reproduced; report in {out}")
