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
    options: dict[str, object] = dict(envs.coexistence_options(env))
    if scenario is not None:
        options["scenario"] = scenario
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
        import torch

        torch.set_num_threads(1)  # the networks are too small for intra-op threads (docs/service.md)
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
    figure: Annotated[list[str] | None, typer.Option(
        "--figure", help="Measure the scenarios this figure of the paper needs (7, 8, 9, 10, 11 or all; "
        "repeatable) on the store, writing their figures files, then render. Without it, only render "
        "docs/results.md from the figures files there are.")] = None,
    scenario: Annotated[list[str] | None, typer.Option(
        "--scenario", help="Measure this scenario (e.g. foraging-2-sb3; repeatable). With --figure: "
        "only those of the figure's scenarios.")] = None,
    database_url: Annotated[str | None, typer.Option(
        envvar="COEXIST_DATABASE_URL", help="The store holding a plan's training seeds.")] = None,
    artifact_root: Annotated[str | None, typer.Option(envvar="COEXIST_ARTIFACT_ROOT")] = None,
    zoo: Annotated[Path | None, typer.Option(
        help="Measure on this store export instead (imported into a scratch store).")] = None,
    plan: Annotated[str | None, typer.Option(
        help="Only versions this plan trained count as training seeds (e.g. particle).")] = None,
    seeds: Annotated[str | None, typer.Option(
        help="Training seeds to evaluate, comma-separated (default: every seed the store has).")] = None,
    episodes_per_seed: Annotated[int, typer.Option(
        help="Episodes per scenario per training seed per method (the paper: 100 setups × 3 "
        "combinations).")] = 300,
    figures_dir: Annotated[Path, typer.Option(help="Where the figures files are.")
                           ] = Path("docs/figures/paper"),
    out: Annotated[Path, typer.Option(help="The Markdown report; its charts go in results/ beside it.")
                   ] = Path("docs/results.md"),
) -> None:
    """The paper's experiments: measure a figure's scenarios (--figure, --scenario), then render
    docs/results.md."""
    import tempfile

    from policy_store.errors import StoreError
    from policy_store.store import PolicyStore
    from policy_store.zoo import import_zoo
    from trainer import results as paper
    from trainer import verdicts as report

    try:
        keys: list[str] = []
        for f in figure or []:
            keys += [k for k in paper.figure_scenarios(f) if k not in keys]
        if scenario:
            known = (*paper.TRAINING, *paper.SCENARIOS)
            unknown = [k for k in scenario if k not in known]
            if unknown:
                raise ValueError(f"unknown scenario {unknown[0]!r}; the scenarios: {', '.join(known)}")
            if figure:
                outside = [k for k in scenario if k not in keys]
                if outside:
                    raise ValueError(f"--scenario {outside[0]} is not among the scenarios of --figure "
                                     f"{', '.join(figure)}: {', '.join(keys)}")
            keys = [k for k in keys if k in scenario] if figure else list(dict.fromkeys(scenario))
        seed_list = None if seeds is None else [int(s) for s in seeds.split(",") if s.strip()]
        if episodes_per_seed < 1:
            raise ValueError("--episodes-per-seed must be at least 1")
        if keys:
            with tempfile.TemporaryDirectory() as tmp:
                if zoo is not None:
                    store = PolicyStore.open(f"sqlite:///{tmp}/zoo.sqlite", f"{tmp}/artifacts",
                                             check_schema=False)
                    store.upgrade()
                    import_zoo(store, zoo, actor="results")
                else:
                    store = PolicyStore.open(database_url, artifact_root)
                try:
                    import torch

                    torch.set_num_threads(1)
                    written = paper.measure(store, keys, figures_dir, plan=plan, seeds=seed_list,
                                            episodes_per_seed=episodes_per_seed,
                                            progress=lambda line: typer.echo(line, err=True))
                finally:
                    store.close()
            if not written:
                raise ValueError(f"the store can play none of {', '.join(keys)}: it needs their "
                                 "environment's policies for two or more training seeds")
        verdicts = report.render(figures_dir, out)
    except (ValueError, StoreError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    held = sum(v.verdict == "reproduced" for v in verdicts)
    measured = sum(v.verdict != "not measured" for v in verdicts)
    typer.echo(f"{held} of {measured} measured claims reproduced ({len(verdicts)} claims); report in {out}")
