"""`coexist env ...`: list, describe and render the environments."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer

env_app = typer.Typer(
    help="Environments (the paper's and installed plugins): list, check, describe, render.",
    no_args_is_help=True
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


@env_app.command("check")
def check_env(
    name: str = typer.Argument(..., help="A registered environment name, or module:factory."),
    option: list[str] = typer.Option([], "--option", "-o", help=_OPTION_HELP),
) -> None:
    """Check that an environment keeps coexist's contract (PettingZoo's API tests, the views, the
    goals, the spec as the store records it); exit 1 on any failure."""
    from trainer.env_check import check

    with _clean_errors():
        findings = check(name, parse_options(option))
    for f in findings:
        mark = "ok  " if f.ok else "FAIL"
        typer.echo(f"{mark} {f.check}" + (f": {f.detail}" if f.detail else ""))
    failed = [f for f in findings if not f.ok]
    if failed:
        typer.echo(f"{name}: {len(failed)} of {len(findings)} checks failed", err=True)
        raise typer.Exit(1)
    typer.echo(f"{name}: all {len(findings)} checks passed")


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


def parse_options(pairs: list[str], flag: str = "--option") -> dict[str, Any]:
    """``["max_steps=20", "goals=[\\"a0\\"]"]`` → ``{"max_steps": 20, "goals": ["a0"]}``; a VALUE
    that is not JSON is taken as a string."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"bad {flag} {pair!r}: expected KEY=VALUE")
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


def train_plan(
    plan: Path = typer.Argument(..., help="A training plan (TOML), e.g. trainer/plans/particle.toml."),
    database_url: str | None = typer.Option(
        None, "--database-url", help="The store's database (default: COEXIST_DATABASE_URL)."),
    artifact_root: str | None = typer.Option(
        None, "--artifact-root", help="Where artifacts live (default: COEXIST_ARTIFACT_ROOT)."),
    jobs: int = typer.Option(0, "--jobs", "-j", help="Jobs side by side (processes); 0 = one per core, "
                             "1 = in this process."),
    out: Path | None = typer.Option(None, "--out", help="Where curves (PNG) and the run summary go "
                                    "(default: runs/<plan name>)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars per job; "
                                  "--no-progress logs job events and progress on stderr instead."),
    ray_address: str | None = typer.Option(
        None, "--ray-address", help="Run the jobs as Ray tasks: a cluster's address (host:6379, ray://host:"
        "10001, auto) or 'local' for a Ray instance on this machine (--jobs CPUs). The store must be "
        "reachable from every worker."),
    only: list[str] | None = typer.Option(
        None, "--only", help="Run just the jobs whose ids match this glob (repeatable), e.g. "
        "'task/bread_*': a long plan split over several runs or machines. Their inputs must be in the "
        "store or selected too."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Only say which jobs are in the store, which would run and which "
        "wait for an input that nothing provides, and where each job with a save in the "
        "checkpoint directory resumes; train nothing."),
    checkpoint_dir: Path | None = typer.Option(
        None, "--checkpoint-dir", help="Where PPO jobs (task, interaction, joint) save their state, so "
        "that a job stopped mid-way resumes from its last save (default: <out>/checkpoints)."),
    checkpoint_every: float = typer.Option(
        300.0, "--checkpoint-every", help="Seconds between a job's saves; 0 turns checkpoints off."),
    device: str | None = typer.Option(
        None, "--device", help="Where PPO jobs train their networks: cpu, cuda or cuda:N (default: the "
        "plan's device, else cpu). The environments always step on the CPU."),
) -> None:
    """Train a plan's policies into the store; jobs already there (same plan and seed) are skipped."""
    from policy_store.config import StoreSettings
    from policy_store.errors import StoreError
    from trainer.executors import InlineExecutor, LocalExecutor, default_workers
    from trainer.plan import PlanError, load_plan, select_jobs
    from trainer.runner import run_plan

    with _clean_errors():
        try:
            parsed = load_plan(plan)
            if only:
                select_jobs(parsed, only)  # a pattern matching nothing: refused before anything runs
        except PlanError as exc:
            raise ValueError(str(exc)) from None
        from trainer.batched import resolve_device

        resolve_device(device or parsed.device)  # a device that is not here: refused before anything runs
        settings = StoreSettings()
        url = database_url or settings.database_url
        out_dir = out or Path("runs") / parsed.name
        if checkpoint_every < 0:
            raise ValueError("--checkpoint-every must be 0 (off) or a number of seconds, "
                             f"got {checkpoint_every}")
        checkpoints = None if checkpoint_every == 0 else (checkpoint_dir or out_dir / "checkpoints")
        if dry_run:
            _print_status(parsed, url, artifact_root, only, checkpoints)
            return
        workers = jobs or default_workers()
        with _plan_progress(parsed, enabled=progress) as (on_event, report_inline):
            executor: Any
            if ray_address is not None:
                from trainer.ray_executor import RayExecutor

                try:
                    executor = RayExecutor(ray_address, num_cpus=jobs or None)
                except RuntimeError as exc:
                    raise ValueError(str(exc)) from None
            elif workers == 1:
                executor = InlineExecutor(report_inline)
            else:
                executor = LocalExecutor(workers)
            try:
                report = run_plan(parsed, database_url=url, artifact_root=artifact_root,
                                  executor=executor, out_dir=out_dir, on_event=on_event,
                                  only=only, checkpoint_dir=checkpoints,
                                  checkpoint_every_s=checkpoint_every, device=device)
            except StoreError as exc:
                raise ValueError(str(exc)) from None
        out_dir.mkdir(parents=True, exist_ok=True)
        summary = {"plan": parsed.name, "trained": report.trained, "skipped": report.skipped,
                   "failed": report.failed, "summaries": report.summaries}
        (out_dir / "run.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        typer.echo(f"{len(report.trained)} trained, {len(report.skipped)} skipped, "
                   f"{len(report.failed)} failed; summary in {out_dir / 'run.json'}")
        for job_id, why in report.failed.items():
            typer.echo(f"failed: {job_id}: {why}", err=True)
        if not report.ok:
            raise typer.Exit(code=1)


def _print_status(plan: Any, url: str, artifact_root: str | None, only: list[str] | None,
                  checkpoints: Path | None) -> None:
    from policy_store.errors import StoreError
    from policy_store.store import PolicyStore
    from trainer.runner import plan_status

    try:
        store = PolicyStore.open(url, artifact_root)
    except StoreError as exc:
        raise ValueError(str(exc)) from None
    try:
        rows = plan_status(plan, store, only, checkpoints)
    finally:
        store.close()
    for row in rows:
        detail = row["ref"] or ", ".join(row.get("waits_for", []))
        if "checkpoint" in row:
            detail = _resumes(row["checkpoint"])
        if "batch" in row:
            seeds = ",".join(str(s) for s in row["batch"]["seeds"])
            detail = f"batch {row['batch']['number']} (seeds {seeds} together) {detail}".rstrip()
        typer.echo(f"{row['job']:<44} {_budget(plan.job(row['job'])):>17}  {row['state']:<12} {detail}")
    counts = {s: sum(r["state"] == s for r in rows) for s in ("done", "to run", "blocked", "not selected")}
    typer.echo(", ".join(f"{n} {s}" for s, n in counts.items() if n))


def _resumes(saved: dict[str, Any]) -> str:
    """A checkpoint's status line: where the job resumes and how its run was going."""
    if "error" in saved:
        return (f"checkpoint unreadable ({saved['error']}): the run would stop on it; "
                "delete it to start afresh")
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(saved["saved_at"]))
    if not saved["episode"]:
        return f"resumes with attempt {saved['attempt']} (saved {when})"
    return (f"resumes at episode {saved['episode']}, attempt {saved['attempt']}: completion "
            f"{saved['recent_completion']:.0%} over its last {saved['recent_episodes']} episodes "
            f"(saved {when})")


def _budget(job: Any) -> str:
    steps = job.env_steps
    return f"{steps:,} env steps" if steps else f"{job.episodes} episodes"


def _done_of_budget(job: Any, stats: dict[str, float]) -> str:
    steps = job.env_steps
    episodes = f"{stats.get('episodes', 0):.0f}"
    if steps:
        return f"{stats.get('env_steps', 0):,.0f}/{steps:,} env steps, {episodes} episodes"
    return f"{episodes}/{job.episodes} episodes"


@contextmanager
def _plan_progress(plan: Any, *, enabled: bool) -> Iterator[tuple[Any, Any]]:
    """One rich progress bar per job (episodes, steps/s, current return), fed by plan events."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bars = Progress(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[speed]:>12} {task.fields[ret]:>28} {task.fields[state]}"),
                    TimeElapsedColumn(), disable=not enabled)
    tasks = {j.id: bars.add_task(j.id, total=j.env_steps or j.episodes, start=False, speed="", ret="",
                                 state="waiting")
             for j in plan.jobs}

    def on_progress(job_id: str, stats: dict[str, float]) -> None:
        counted = "env_steps" if plan.job(job_id).env_steps else "episodes"
        fields: dict[str, Any] = {"completed": stats.get(counted, 0)}
        if "attempt" in stats:
            status = "abandoned" if stats.get("abandoned") else "running"
            fields["state"] = f"attempt {stats['attempt']:.0f} {status}"
        if "steps_per_s" in stats:
            fields["speed"] = f"{stats['steps_per_s']:,.0f} st/s"
        if stats.get("mean_return") == stats.get("mean_return") and "mean_return" in stats:
            fields["ret"] = f"return {stats['mean_return']:.3g}"
            done = stats.get("completion_rate")
            if done is not None and done == done:
                fields["ret"] += f", {done:.0%} complete"
        bars.update(tasks[job_id], **fields)

    if not enabled:  # a log instead: one line per job event, progress at most once a minute
        yield _event_log(plan)
        return

    def on_event(job_id: str, event: str, details: dict[str, Any]) -> None:
        task = tasks[job_id]
        if event == "started":
            bars.start_task(task)
            bars.update(task, state="running")
        elif event == "progress":
            on_progress(job_id, details)
        elif event in ("skipped", "finished"):
            bars.update(task, completed=plan.job(job_id).episodes, state=f"{event} {details.get('ref', '')}")
        elif event == "failed":
            bars.update(task, state="failed")

    with bars:
        yield on_event, on_progress


PROGRESS_LOG_INTERVAL_S = 60.0


def _log_line(text: str) -> None:
    typer.echo(f"{time.strftime('%H:%M:%S')} {text}", err=True)


def _event_log(plan: Any) -> tuple[Any, Any]:
    """``--no-progress``: plan events as log lines on stderr (for runs under nohup, CI, a pipe);
    (the event hook, the progress hook of inline jobs). A job's progress is logged at most once
    per PROGRESS_LOG_INTERVAL_S."""
    last_logged: dict[str, float] = {}

    def on_progress(job_id: str, stats: dict[str, float]) -> None:
        if stats.get("abandoned"):  # always logged: a restart is an event, not a progress tick
            _log_line(f"{job_id}: attempt {stats['attempt']:.0f} abandoned after "
                      f"{stats['episodes']:.0f} episodes (completion {stats['window_completion']:.3g} "
                      "in the restart rule's window)")
            return
        now = time.monotonic()
        if now - last_logged.get(job_id, -PROGRESS_LOG_INTERVAL_S) < PROGRESS_LOG_INTERVAL_S:
            return
        last_logged[job_id] = now
        parts = [f"{job_id}: {_done_of_budget(plan.job(job_id), stats)}"]
        if "attempt" in stats:
            parts[0] += f" (attempt {stats['attempt']:.0f})"
        if "steps_per_s" in stats:
            parts.append(f"{stats['steps_per_s']:,.0f} steps/s")
        for key, label in (("mean_return", "return"), ("completion_rate", "completion")):
            value = stats.get(key)
            if value is not None and value == value:
                parts.append(f"{label} {value:.3g}")
        _log_line(", ".join(parts))

    def on_event(job_id: str, event: str, details: dict[str, Any]) -> None:
        if event == "progress":
            on_progress(job_id, details)
        elif event == "started":
            _log_line(f"{job_id}: started, {_budget(plan.job(job_id))}")
        elif event in ("skipped", "finished"):
            summary = details.get("summary") or {}
            extra = "".join(f", {k} {summary[k]:.3g}" for k in ("wall_time_s", "final_completion_rate")
                            if isinstance(summary.get(k), int | float))
            _log_line(f"{job_id}: {event} {details.get('ref', '')}{extra}")
        elif event == "failed":
            _log_line(f"{job_id}: failed: {details.get('error')}")

    return on_event, on_progress
