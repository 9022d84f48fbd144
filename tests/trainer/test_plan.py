"""Training plans: parsing, a tiny plan end to end into a temporary store, resuming after a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest

from policy_store.store import PolicyStore
from trainer.executors import Executor, InlineExecutor, LocalExecutor
from trainer.plan import PlanError, load_plan, parse_plan, select_jobs
from trainer.runner import PlanReport, run_plan

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "trainer" / "plans" / "tiny.toml"


def _store(url: str, root: Path) -> PolicyStore:
    store = PolicyStore.open(url, str(root / "artifacts"), check_schema=False)
    store.upgrade()
    return store


def _run(url: str, root: Path, executor: Executor | None = None) -> PlanReport:
    return run_plan(load_plan(TINY), database_url=url, artifact_root=str(root / "artifacts"),
                    executor=executor or InlineExecutor(), out_dir=root / "run")


def _digests(store: PolicyStore) -> dict[str, str]:
    return {v.ref: v.digest for v in store.list_versions(limit=100).items}


def test_every_shipped_plan_parses_into_the_papers_graph() -> None:
    # The paper's budgets, but cooking's 10000 (its 6000 left recipes at 81-96%, short of 90%) and
    # bread_tomato's 16000 (85.5% at 10000).
    budgets = {"cooking": 10000, "particle": 200, "foraging": 1000}
    longer = {"bread_tomato": 16000}
    for env, episodes in budgets.items():
        plan = load_plan(ROOT / "trainer" / "plans" / f"{env}.toml")
        assert plan.seeds == tuple(range(10)) and plan.seed_batch == 10  # the paper's ten seeds
        tasks = [j for j in plan.jobs if j.kind == "task"]
        assert tasks and all(j.episodes == longer.get(j.goal, episodes) for j in tasks)
        for job in plan.jobs:
            if job.kind != "task":
                assert plan.depends[job.id] and all(d.startswith("task/") for d in plan.depends[job.id])


def test_every_plan_file_in_the_repo_parses() -> None:
    shipped = sorted((ROOT / "trainer" / "plans").glob("*.toml"))
    experiments = sorted((ROOT / "experiments" / "plans").glob("*.toml"))
    assert {p.stem for p in shipped} >= {"cooking", "particle", "particle-scaling", "foraging"}
    assert {p.stem for p in experiments} >= {"cooking-short", "cooking-zoo", "cooking-paper-pair"}
    for path in shipped + experiments:
        assert load_plan(path).jobs
    short = load_plan(ROOT / "experiments" / "plans" / "cooking-short.toml")
    task = next(j for j in short.jobs if j.kind == "task")
    assert task.episodes == 400 and task.ppo["entropy_anneal_steps"] == 267  # two thirds, as 4000 of 6000


def test_tiny_plan_end_to_end_then_everything_is_skipped(database_url: str, tmp_path: Path) -> None:
    store = _store(database_url, tmp_path)
    report = _run(database_url, tmp_path)
    assert report.ok and not report.skipped
    assert set(report.trained) == {"task/a0/seed0", "task/e4/seed0", "goal_inference/seed0",
                                   "interaction/a0/seed0", "joint/e4+a0/seed0"}
    interaction = store.get_version("particle/interaction/a0@1")
    assert interaction.trained_against == ("particle/task/a0@1",)
    assert "production" in interaction.aliases
    joint = store.get_version("particle/joint/e4+a0@1")
    assert joint.trained_against == ("particle/task/a0@1",)  # the partner's task policy
    assert joint.metadata["training_cost"]["env_steps"] == 10 * 10
    assert joint.metadata["training_cost"]["combinations_for_this_team_size"] == 35 * 35
    task = store.get_version("particle/task/a0@1")
    meta: dict[str, Any] = task.metadata
    assert meta["seed"] == 0 and meta["plan"]["name"] == "tiny" and meta["budget"] == {"episodes": 20}
    assert meta["hyperparameters"]["rollout_steps"] == 100 and meta["hyperparameters"]["gamma"] == 0.99
    assert len(meta["curves"]["episode_return"]) == 20 and meta["code_revision"]
    assert meta["env_revision"] == 1  # particle is at its first revision
    gi = store.get_version("particle/goal_inference@1")
    assert len(gi.metadata["accuracy_by_time"]) == 10
    assert gi.trained_against == ("particle/task/a0@1", "particle/task/e4@1")
    assert (tmp_path / "run" / "task_a0_seed0.png").stat().st_size > 1000
    store.load("particle/interaction/a0@1").build_module()  # loads as the service would

    again = _run(database_url, tmp_path)
    assert not again.trained and set(again.skipped) == set(report.trained)
    assert len(store.list_versions(limit=100).items) == 5
    store.close()


def test_the_plan_alias_stays_on_the_first_seed_and_each_version_takes_its_seeds(tmp_path: Path) -> None:
    # Seeds 1 and 2 first, in one run, then seed 0 in a second run, then seed 3: production is on
    # seed 0's version from the moment it exists, no other seed's version ever holds it, and each
    # version is reachable by its seed's alias.
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = _store(url, tmp_path)
    plan = parse_plan(tomllib.loads(TINY.read_text()) | {"seeds": [0, 1, 2, 3]})

    def run(only: list[str]) -> PlanReport:
        return run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                        executor=InlineExecutor(), out_dir=tmp_path / "run", only=only)

    def holders() -> dict[int, list[str]]:
        return {v.metadata["seed"]: sorted(v.aliases) for v in store.list_versions(limit=100).items}

    assert run(["task/a0/seed1", "task/a0/seed2"]).ok
    assert holders() == {1: ["seed-1"], 2: ["seed-2"]}
    assert run(["task/a0/seed0"]).ok
    assert holders() == {0: ["production", "seed-0"], 1: ["seed-1"], 2: ["seed-2"]}
    assert run(["task/a0/seed3"]).ok
    assert holders() == {0: ["production", "seed-0"], 1: ["seed-1"], 2: ["seed-2"], 3: ["seed-3"]}
    assert store.get_version("particle/task/a0:production").metadata["seed"] == 0
    assert store.get_version("particle/task/a0:seed-2").metadata["seed"] == 2
    store.close()


def test_resume_after_a_killed_run_skips_finished_jobs_and_reproduces_the_weights(tmp_path: Path) -> None:
    reference_root = tmp_path / "reference"
    reference_url = f"sqlite:///{reference_root}/s.sqlite"
    reference_root.mkdir()
    reference = _store(reference_url, reference_root)
    assert _run(reference_url, reference_root, LocalExecutor(2)).ok  # two worker processes

    root = tmp_path / "killed"
    root.mkdir()
    url = f"sqlite:///{root}/s.sqlite"
    store = _store(url, root)
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", url, "--artifact-root", str(root / "artifacts"), "--jobs", "1",
           "--no-progress", "--out", str(root / "run")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=os.environ | {"PYTHONHASHSEED": "0"})
    deadline = time.monotonic() + 60
    while not store.list_versions(limit=10).items and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = _digests(store)
    assert before, "the first run registered nothing before it was killed"

    report = _run(url, root)
    assert report.ok
    assert {store.get_version(ref).ref for ref in report.skipped.values()} == set(before)
    assert set(report.trained) | set(report.skipped) == set(load_plan(TINY).depends)
    assert _digests(store) == _digests(reference)  # same seed, same weights, killed or not
    store.close()
    reference.close()


def _children(pid: int) -> set[int]:
    """The live (not zombie) processes whose parent is ``pid``."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_the_workers_stop_when_the_run_is_killed(tmp_path: Path) -> None:
    plan = tmp_path / "long.toml"  # two task jobs long enough to be running when the signal comes
    plan.write_text(TINY.read_text().replace("episodes = 20", "episodes = 200000"))
    url = f"sqlite:///{tmp_path}/s.sqlite"
    _store(url, tmp_path).close()
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(plan),
           "--only", "task/*", "--database-url", url, "--artifact-root", str(tmp_path / "artifacts"),
           "--jobs", "2", "--no-progress", "--out", str(tmp_path / "run")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    started = 0
    deadline = time.monotonic() + 120
    while started < 2 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        assert line, f"the run ended before its jobs started (rc {proc.poll()})"
        started += line.rstrip().endswith("started, 200000 episodes")
    workers: set[int] = set()
    while len(workers) < 2 and time.monotonic() < deadline:
        workers = {p for p in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()}
        time.sleep(0.05)
    assert len(workers) == 2
    proc.send_signal(signal.SIGTERM)  # to the main process alone, as `kill PID` does
    proc.wait(timeout=30)
    deadline = time.monotonic() + 60  # a worker still importing torch checks once it has
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = {p: Path(f"/proc/{p}/stat").read_text()[:60] for p in workers if _alive(p)}
    for p in left:  # do not leave them running when the assertion fails
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers outlived their killed run: {left}"


def _tiny_raw() -> dict[str, Any]:
    return tomllib.loads(TINY.read_text())


@pytest.mark.parametrize(("change", "message"), [
    (lambda r: r.update(extra=1), "unknown key"),
    (lambda r: r.pop("task"), r"needs a \[task\]"),
    (lambda r: r["task"].update(goals=["zz"]), "unknown goal 'zz'"),
    (lambda r: r["task"].update(episodes=0), "episodes must be a positive integer"),
    (lambda r: r["ppo"].update(gama=0.9), "unknown ppo setting"),
    (lambda r: r["interaction"].update(goals=["c2"]), r"needs task policies for \['c2'\]"),
    (lambda r: r["joint"].update(goals=["a0"]), "joined by"),
    (lambda r: r.update(env="kitchen"), "unknown environment"),
    (lambda r: r["task"].update(goal_episodes={"c2": 5}), r"goal_episodes: \['c2'\] not among"),
    (lambda r: r["task"].update(goal_episodes={"a0": -1}), "goal_episodes.a0 must be a positive"),
    (lambda r: r["joint"].update(goal_episodes=3), "goal_episodes must be a table"),
])
def test_bad_plans_are_refused_naming_the_problem(change: Any, message: str) -> None:
    raw = _tiny_raw()
    change(raw)
    with pytest.raises(PlanError, match=message):
        parse_plan(raw)


def test_fingerprints_change_with_settings_and_inputs() -> None:
    base = parse_plan(_tiny_raw())
    raw = _tiny_raw()
    raw["task"]["episodes"] = 21
    changed = parse_plan(raw)
    fp = {j.id: j.fingerprint for j in base.jobs}
    fp2 = {j.id: j.fingerprint for j in changed.jobs}
    assert all(fp[k] != fp2[k] for k in fp)  # every job reads a task policy, so all change
    raw = _tiny_raw()
    raw["joint"]["episodes"] = 11
    assert {j.id for j in parse_plan(raw).jobs if j.fingerprint != fp[j.id]} == {"joint/e4+a0/seed0"}


def test_an_env_revision_from_2_on_is_part_of_every_fingerprint(monkeypatch: pytest.MonkeyPatch) -> None:
    import trainer.envs.cooking as cooking

    plan = ROOT / "trainer" / "plans" / "cooking.toml"
    now = {j.id: j.fingerprint for j in load_plan(plan).jobs}
    monkeypatch.setattr(cooking, "REVISION", 1)
    before = {j.id: j.fingerprint for j in load_plan(plan).jobs}
    assert cooking.REVISION == 1 and all(now[k] != before[k] for k in now)
    # An env at revision 1 (particle) keeps the fingerprints from before revisions existed: these
    # are the tiny plan's as computed by the code of 8b5586f.
    assert {j.id: j.fingerprint for j in load_plan(TINY).jobs} == {
        "task/a0/seed0": "99da8f4b1b7f2ee2", "task/e4/seed0": "1161aa97370a5727",
        "goal_inference/seed0": "d287a66ca20c6628", "interaction/a0/seed0": "4e06c5ce4f4a7c3e",
        "joint/e4+a0/seed0": "f18e738aabaef261"}


def test_goal_episodes_override_one_goals_budget_and_only_its_fingerprint() -> None:
    base = parse_plan(_tiny_raw())
    raw = _tiny_raw()
    raw["task"]["goal_episodes"] = {"e4": 30}
    changed = parse_plan(raw)
    assert {j.id: j.episodes for j in changed.jobs if j.kind == "task"} == {
        "task/a0/seed0": 20, "task/e4/seed0": 30}
    moved = {j.id for j, k in zip(base.jobs, changed.jobs, strict=True) if j.fingerprint != k.fingerprint}
    # e4's task policy and what reads it: GI (the joint learner pursues e4 itself and reads a0's).
    assert moved == {"task/e4/seed0", "goal_inference/seed0"}


def test_only_runs_the_selected_jobs_and_then_their_dependents(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = _store(url, tmp_path)
    plan = load_plan(TINY)
    with pytest.raises(PlanError, match="matches no job"):
        select_jobs(plan, ["task/zz*"])

    def run(only: list[str]) -> PlanReport:
        return run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                        executor=InlineExecutor(), out_dir=tmp_path / "run", only=only)

    # The interaction job alone: its task policy is neither in the store nor selected.
    first = run(["interaction/*"])
    assert not first.trained and set(first.failed) == {"interaction/a0/seed0"}
    assert "task/a0/seed0 is not in the store" in first.failed["interaction/a0/seed0"]
    assert not store.list_versions(limit=10).items  # nothing written

    second = run(["task/a0/*"])
    assert second.ok and set(second.trained) == {"task/a0/seed0"}
    third = run(["interaction/*", "joint/*"])  # joint needs only a0's task policy (e4 is the learner's)
    assert third.ok and set(third.trained) == {"interaction/a0/seed0", "joint/e4+a0/seed0"}
    assert set(third.skipped) == {"task/a0/seed0"}
    rest = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                    executor=InlineExecutor(), out_dir=tmp_path / "run")
    assert set(rest.trained) == {"task/e4/seed0", "goal_inference/seed0"}
    assert len(store.list_versions(limit=100).items) == 5
    store.close()


def test_the_cli_refuses_an_only_pattern_that_matches_nothing(tmp_path: Path) -> None:
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", f"sqlite:///{tmp_path}/s.sqlite", "--only", "tasks/*", "--no-progress"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--only 'tasks/*' matches no job" in out.stderr


def test_no_progress_logs_one_line_per_job_event(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/s.sqlite"
    _store(url, tmp_path).close()
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", url, "--artifact-root", str(tmp_path / "artifacts"), "--jobs", "1",
           "--no-progress", "--out", str(tmp_path / "run"), "--only", "task/*"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stderr.splitlines()
    for job in ("task/a0/seed0", "task/e4/seed0"):
        assert any(f"{job}: started, 20 episodes" in line for line in lines), lines
        finished = [line for line in lines if f"{job}: finished particle/task/" in line]
        assert len(finished) == 1 and "wall_time_s" in finished[0], lines
        progress = [line for line in lines if f"{job}: " in line and "/20 episodes" in line]
        assert len(progress) == 1  # at most one a minute: the first report only
    assert "2 trained, 0 skipped, 0 failed" in out.stdout


def test_a_plan_split_over_two_stores_resumes_from_an_exported_zoo(tmp_path: Path) -> None:
    from policy_store.zoo import export_zoo, import_zoo

    plan = load_plan(TINY)
    first_url, second_url = f"sqlite:///{tmp_path}/a.sqlite", f"sqlite:///{tmp_path}/b.sqlite"
    first, second = _store(first_url, tmp_path / "a"), _store(second_url, tmp_path / "b")
    done = run_plan(plan, database_url=first_url, artifact_root=str(tmp_path / "a" / "artifacts"),
                    executor=InlineExecutor(), out_dir=tmp_path / "run", only=["task/*"])
    assert done.ok and len(done.trained) == 2
    export_zoo(first, tmp_path / "carry", envs=["particle"])
    import_zoo(second, tmp_path / "carry", actor="test")
    rest = run_plan(plan, database_url=second_url, artifact_root=str(tmp_path / "b" / "artifacts"),
                    executor=InlineExecutor(), out_dir=tmp_path / "run")
    assert rest.ok and set(rest.skipped) == {"task/a0/seed0", "task/e4/seed0"}
    assert set(rest.trained) == {"goal_inference/seed0", "interaction/a0/seed0", "joint/e4+a0/seed0"}
    interaction = second.get_version(rest.trained["interaction/a0/seed0"])
    partner = second.get_version(interaction.trained_against[0])
    assert partner.digest == first.get_version(done.trained["task/a0/seed0"]).digest
    first.close()
    second.close()


def test_dry_run_says_what_is_done_what_would_run_and_what_waits(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = _store(url, tmp_path)
    plan = load_plan(TINY)
    assert run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                    executor=InlineExecutor(), out_dir=tmp_path / "run", only=["task/a0/*"]).ok
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", url, "--artifact-root", str(tmp_path / "artifacts"), "--dry-run",
           "--only", "interaction/*", "--only", "goal_inference/*"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    state = {line.split()[0]: line for line in out.stdout.splitlines() if "/seed0" in line}
    assert "done" in state["task/a0/seed0"] and "particle/task/a0@1" in state["task/a0/seed0"]
    assert "to run" in state["interaction/a0/seed0"]
    assert "blocked" in state["goal_inference/seed0"] and "task/e4/seed0" in state["goal_inference/seed0"]
    assert "not selected" in state["task/e4/seed0"] and "not selected" in state["joint/e4+a0/seed0"]
    assert out.stdout.splitlines()[-1] == "1 done, 1 to run, 1 blocked, 2 not selected"
    assert len(store.list_versions(limit=10).items) == 1  # nothing trained
    store.close()


def test_dry_run_says_where_a_checkpointed_job_resumes(tmp_path: Path) -> None:
    from trainer.checkpoint import Checkpoint
    from trainer.jobs import checkpoint_for

    url = f"sqlite:///{tmp_path}/s.sqlite"
    _store(url, tmp_path).close()
    jobs = {j.id: j for j in load_plan(TINY).jobs}
    saves = tmp_path / "saves"
    log = {"returns": [0.0] * 8, "lengths": [10] * 8, "completed": [False] * 4 + [True, False, True, True]}
    checkpoint_for(jobs["task/a0/seed0"], saves).save(
        {"seed": 0, "attempt": 1, "runner": {"log": log, "env_steps": 80}})
    checkpoint_for(jobs["task/e4/seed0"], saves).save({"attempt": 2})  # between two attempts
    stale = checkpoint_for(jobs["interaction/a0/seed0"], saves)  # saved under another fingerprint
    Checkpoint(stale.path, tag="another fingerprint").save(
        {"seed": 0, "runner": {"log": log, "env_steps": 80}})
    checkpoint_for(jobs["joint/e4+a0/seed0"], saves).path.write_bytes(b"not a checkpoint")
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", url, "--artifact-root", str(tmp_path / "artifacts"), "--dry-run",
           "--checkpoint-dir", str(saves)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    state = {line.split()[0]: line for line in out.stdout.splitlines() if "/seed0" in line}
    resumes = "resumes at episode 8, attempt 2: completion 38% over its last 8 episodes"
    assert resumes in state["task/a0/seed0"]
    assert "resumes with attempt 3" in state["task/e4/seed0"]
    assert "to run" in state["interaction/a0/seed0"] and "resumes" not in state["interaction/a0/seed0"]
    assert "checkpoint unreadable" in state["joint/e4+a0/seed0"]  # said, not a crash


def test_a_job_another_run_registered_meanwhile_is_reused_not_trained_again(tmp_path: Path) -> None:
    from trainer.jobs import run_job

    class Racing(InlineExecutor):
        """Another run on the same store registers task/a0 just before this run's job starts."""

        def submit(self, job: Any, ctx: Any) -> Any:
            if job.id == "task/a0/seed0":
                self.raced = run_job(job, ctx, lambda job_id, stats: None)["ref"]
            return super().submit(job, ctx)

    url = f"sqlite:///{tmp_path}/s.sqlite"
    _store(url, tmp_path).close()
    executor = Racing()
    report = run_plan(load_plan(TINY), database_url=url, artifact_root=str(tmp_path / "artifacts"),
                      executor=executor, out_dir=tmp_path / "run", only=["task/a0/*"])
    assert report.ok and report.skipped == {"task/a0/seed0": executor.raced} and not report.trained
    store = _store(url, tmp_path)
    try:
        assert [v.ref for v in store.list_versions(kind="task", limit=10).items] == [executor.raced]
    finally:
        store.close()
