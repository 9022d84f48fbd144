"""The `coexist` command: one Typer app that mounts each package's commands.

Heavy imports (torch, the environments) happen inside commands, so `coexist --help` stays fast.
"""

from __future__ import annotations

from typing import Annotated, Literal

import typer

from policy_store.cli import app as store_app
from policy_store.cli import token_app
from service.policies_cli import app as policies_app
from trainer.cli import env_app, train_plan
from trainer.evaluate_cli import evaluate_command, results_command

app = typer.Typer(
    name="coexist",
    help="Policies that coexist: a policy store, a trainer and an entropy-blending inference service.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(store_app, name="store")
app.add_typer(token_app, name="token")
app.add_typer(policies_app, name="policies")
app.add_typer(env_app, name="env")
app.command("train")(train_plan)
app.command("evaluate")(evaluate_command)
app.command("results")(results_command)


@app.command()
def serve(
    rest_port: Annotated[int, typer.Option(help="REST port (FastAPI).")] = 8000,
    grpc_port: Annotated[int, typer.Option(help="gRPC port; 0 disables gRPC.")] = 50051,
    host: Annotated[str, typer.Option(help="Address to bind both APIs to.")] = "127.0.0.1",
    grace: Annotated[float, typer.Option(help="Seconds to drain requests in flight on SIGTERM.")] = 10.0,
    drain_delay: Annotated[float, typer.Option(
        envvar="COEXIST_DRAIN_DELAY_S",
        help="Seconds /readyz says 503 after SIGTERM before the listeners close.")] = 0.0,
    backend: Annotated[Literal["auto", "torch", "onnxruntime"] | None, typer.Option(
        help="What runs the stacked forwards (default: COEXIST_BACKEND, else auto: onnxruntime "
             "when installed, else torch).")] = None,
    database_url: Annotated[str | None, typer.Option(envvar="COEXIST_DATABASE_URL")] = None,
    artifact_root: Annotated[str | None, typer.Option(envvar="COEXIST_ARTIFACT_ROOT")] = None,
    log_level: Annotated[str, typer.Option(help="debug | info | warning")] = "info",
    workers: Annotated[int, typer.Option(
        min=1, envvar="COEXIST_WORKERS",
        help="Server processes on the same ports (SO_REUSEPORT), each with its own engine and "
             "cache, under a supervisor that restarts them; 1 is one process, no supervisor.")] = 1,
) -> None:
    """Serve blended action distributions over REST and gRPC until SIGTERM, then drain."""
    import asyncio
    import logging

    from pydantic import ValidationError

    from policy_store.errors import StoreError
    from policy_store.networks.backends import BackendUnavailableError, resolve_backend
    from policy_store.store import PolicyStore
    from service.config import ServiceSettings
    from service.serve import ServeOptions
    from service.serve import serve as run

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    try:
        settings = ServiceSettings() if backend is None else ServiceSettings(backend=backend)
        resolve_backend(settings.backend)
        store = PolicyStore.open(database_url, artifact_root)
    except ValidationError as exc:
        typer.echo(f"error: bad configuration: {exc}", err=True)
        raise typer.Exit(2) from None
    except BackendUnavailableError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    options = ServeOptions(rest_host=host, rest_port=rest_port, grpc_host=host,
                           grpc_port=grpc_port or None, grace_s=grace, drain_delay_s=drain_delay,
                           log_level=log_level, workers=workers)
    try:
        if workers > 1:
            from service.supervisor import supervise

            store.close()  # each worker opens its own; the supervisor forks them holding none
            status = supervise(settings, options, database_url, artifact_root)
            if status:
                raise typer.Exit(status)
        else:
            asyncio.run(run(store, settings, options))
    except OSError as exc:
        typer.echo(f"error: cannot listen: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        store.close()


def main() -> None:
    """Console-script entry point."""
    from policy_store.extras import missing_extra_message

    try:
        app()
    except ModuleNotFoundError as exc:  # a command of a role whose extra this install lacks
        message = missing_extra_message(exc)
        if message is None:
            raise
        typer.echo(f"error: {message}", err=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
