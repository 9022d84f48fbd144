"""Faults: tampered artifacts, concurrent writers, a registration killed half-way."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from policy_store.errors import ArtifactIntegrityError
from policy_store.store import PolicyStore
from service.cli import app
from tests.policy_store.helpers import toy_spec, toy_weights

REPO = Path(__file__).resolve().parents[2]


def _blob_path(store: PolicyStore, digest: str) -> Path:
    return Path(store.artifacts.describe()) / "sha256" / digest[:2] / digest


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_a_damaged_artifact_is_refused_and_verify_reports_it(
    store: PolicyStore, database_url: str, damage: str
) -> None:
    good = store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t")
    bad = store.register("toy", "task", "green", toy_weights(seed=2), toy_spec(), actor="t")
    path = _blob_path(store, bad.digest)
    data = path.read_bytes()
    if damage == "flip":
        path.write_bytes(data[:-5] + bytes([data[-5] ^ 0xFF]) + data[-4:])
    elif damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.unlink()
    with pytest.raises(ArtifactIntegrityError, match=r"toy/task/green@1"):
        store.load("toy/task/green@1")
    assert store.load(good.ref).version == good
    report = store.verify()
    assert report.checked == 2 and not report.ok
    assert [ref for ref, _ in report.problems] == ["toy/task/green@1"]

    result = CliRunner().invoke(app, ["store", "verify", "--database-url", database_url,
                                      "--artifact-root", store.artifacts.describe()])
    assert result.exit_code == 1
    assert "FAIL toy/task/green@1" in result.output
    assert "checked 2 versions: 1 problem(s)" in result.output


def test_registering_the_same_weights_again_repairs_a_same_size_corruption(
    store: PolicyStore, database_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    weights = toy_weights(seed=3)
    first = store.register("toy", "task", "red", weights, toy_spec(), actor="t")
    path = _blob_path(store, first.digest)
    data = path.read_bytes()
    path.write_bytes(data[:-5] + bytes([data[-5] ^ 0xFF]) + data[-4:])  # same size, other bytes
    assert path.stat().st_size == len(data) and not store.verify().ok
    with caplog.at_level("WARNING", logger="policy_store.artifacts"):
        again = store.register("toy", "task", "red", weights, toy_spec(), actor="t")
    assert again.digest == first.digest and path.read_bytes() == data  # the blob is whole again
    assert any("does not match its digest" in r.getMessage() for r in caplog.records)
    report = store.verify()
    assert report.ok and report.checked == 2
    assert store.load(first.ref).version == first
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".tmp-")]  # no leftovers


def _register_many(url: str, root: str, worker: int, count: int, barrier: object) -> None:
    store = PolicyStore.open(url, root)
    barrier.wait()  # type: ignore[attr-defined]
    for i in range(count):
        store.register("toy", "task", "red", toy_weights(seed=worker * 100 + i), toy_spec(),
                       actor=f"worker-{worker}")
    store.close()


def test_eight_processes_registering_at_once_get_consecutive_numbers(
    store: PolicyStore, database_url: str
) -> None:
    workers, each = 8, 5
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(workers)
    procs = [ctx.Process(target=_register_many,
                         args=(database_url, store.artifacts.describe(), w, each, barrier))
             for w in range(workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0] * workers
    versions = store.list_versions(limit=1000).items
    assert sorted(v.number for v in versions) == list(range(1, workers * each + 1))
    by_worker = {f"worker-{w}": 0 for w in range(workers)}
    for v in versions:
        by_worker[v.registered_by] += 1
    assert set(by_worker.values()) == {each}
    assert store.verify().ok


KILLED_REGISTRATION = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import policy_store.store as st
    from tests.policy_store.helpers import toy_spec, toy_weights

    url, root, marker = sys.argv[1:4]
    real_audit = st._audit

    def stall(s, actor, action, subject, **kw):
        real_audit(s, actor, action, subject, **kw)
        if action == "version.register":
            s.flush()  # the version row is written inside the open transaction
            Path(marker).write_text("in the middle")
            time.sleep(600)

    st._audit = stall
    store = st.PolicyStore.open(url, root)
    store.register("toy", "task", "red", toy_weights(seed=42), toy_spec(), actor="doomed")
""")


def test_a_registration_killed_half_way_leaves_nothing_visible(
    store: PolicyStore, database_url: str, tmp_path: Path
) -> None:
    marker = tmp_path / "marker"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_REGISTRATION, database_url, store.artifacts.describe(),
         str(marker)],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None, "the registering process died before the kill"
            assert time.monotonic() < deadline, "the registration never reached its midpoint"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert store.list_versions(limit=10).items == ()
    report = store.verify()
    assert report.ok and report.checked == 0
    assert len(report.orphans) == 1  # the artifact was durable before the row; nothing refers to it
    # The dead writer's lock is gone: the next registration goes through and takes number 1.
    v = store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="next")
    assert v.number == 1
    assert [e.action for e in store.audit(action="version.register").items] == ["version.register"]
