"""Policy store: registration throughput, filtered listing at 10,000 versions, cold load + verify.

Issue 2's targets on this machine: listing p50 < 5 ms at 10,000 versions, cold load (lookup,
read, SHA-256, header and spec checks, building the torch module) < 10 ms for a 100k-parameter
policy; registration throughput recorded for SQLite and PostgreSQL.

Run: ``make bench`` or ``.venv/bin/python -m benchmarks.run store``. PostgreSQL is measured when
``COEXIST_BENCH_POSTGRES_URL`` (or ``COEXIST_TEST_POSTGRES_URL``) names a server.
"""

from __future__ import annotations

import os
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, insert, select, text
from sqlalchemy.engine import make_url

from benchmarks.common import percentiles, time_each, write_result
from policy_store import db
from policy_store.artifacts import encode_safetensors
from policy_store.models import PolicyRow, VersionRow
from policy_store.networks import init_tensors, parameter_count, parse_spec
from policy_store.store import PolicyStore
from trainer.architecture import paper_spec

REGISTER = 1_000
LISTED = 10_000
GOALS = [f"g{i}" for i in range(20)]
OBS = 700  # a 700 -> 64 -> 64 policy + critic is ~100k parameters


def _env(store: PolicyStore) -> None:
    store.register_environment(
        "bench", {"task": [OBS], "interaction": [OBS], "goal_inference": [3, OBS]}, 5, GOALS,
        actor="bench",
    )


def _register(store: PolicyStore, n: int) -> dict[str, float]:
    spec = paper_spec("task", [OBS], action_count=5)
    parsed = parse_spec(spec)
    blobs = [encode_safetensors(init_tensors(parsed, seed=i)) for i in range(20)]
    t0 = time.perf_counter()
    for i in range(n):
        store.register("bench", "task", GOALS[i % len(GOALS)], blobs[i % len(blobs)], spec,
                       actor="bench")
    elapsed = time.perf_counter() - t0
    return {"versions": n, "seconds": elapsed, "versions_per_s": n / elapsed,
            "parameters": parameter_count(parsed), "artifact_bytes": len(blobs[0])}


def _bulk_fill(url: str, total: int) -> None:
    """Top the index up to ``total`` versions with rows that reuse existing artifacts."""
    engine = db.make_engine(url)
    with db.transaction(engine, write=True) as s:
        template = s.scalars(select(VersionRow).limit(1)).one()
        policies = list(s.scalars(select(PolicyRow.id)))
        have = s.scalar(text("SELECT count(*) FROM versions")) or 0
        rows: list[dict[str, Any]] = []
        start = {pid: (s.scalar(text("SELECT max(number) FROM versions WHERE policy_id = :p"),
                                {"p": pid}) or 0) for pid in policies}
        for i in range(total - have):
            pid = policies[i % len(policies)]
            start[pid] += 1
            rows.append(dict(policy_id=pid, number=start[pid], digest=template.digest,
                             size_bytes=template.size_bytes, spec=template.spec, metadata_={},
                             registered_by="bulk" if i % 2 else "bench",
                             registered_at=datetime.now(UTC)))
        if rows:
            s.execute(insert(VersionRow), rows)
    engine.dispose()


def _listing(store: PolicyStore) -> dict[str, Any]:
    last_page = store.list_versions(limit=1000)
    token = None
    for _ in range(LISTED // 1000 - 1):
        token = last_page.next_token
        last_page = store.list_versions(limit=1000, page_token=token)
    cases = {
        "first_page_50": lambda: store.list_versions(limit=50),
        "env_kind_goal_50": lambda: store.list_versions(env="bench", kind="task", goal="g7",
                                                        limit=50),
        "registered_by_50": lambda: store.list_versions(registered_by="bulk", limit=50),
        "deep_page_50": lambda: store.list_versions(limit=50, page_token=token),
    }
    return {name: percentiles(time_each(fn, repeat=200)) for name, fn in cases.items()}


def _cold_load(store: PolicyStore) -> dict[str, Any]:
    refs = [v.ref for v in store.list_versions(limit=20).items]
    store.load(refs[0]).build_module()  # import torch and warm the code paths once
    samples, lookups = [], []
    for i in range(200):
        ref = refs[i % len(refs)]
        t0 = time.perf_counter()
        version = store.get_version(ref)
        t1 = time.perf_counter()
        store.load_version(version).build_module()
        samples.append(time.perf_counter() - t0)
        lookups.append(t1 - t0)
    return {"load_verify_build": percentiles(samples), "index_lookup": percentiles(lookups)}


def _run(url: str, root: str) -> dict[str, Any]:
    store = PolicyStore.open(url, root, check_schema=False)
    store.upgrade()
    _env(store)
    figures: dict[str, Any] = {"register": _register(store, REGISTER)}
    _bulk_fill(url, LISTED)
    figures["versions_listed_over"] = len(store.list_versions(limit=1000).items) and LISTED
    figures["list"] = _listing(store)
    figures["cold_load"] = _cold_load(store)
    store.close()
    return figures


def _postgres_database(base: str) -> tuple[str, Any]:
    name = f"coexist_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(base).set(database=name).render_as_string(hide_password=False), drop


def main() -> None:
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        figures["sqlite"] = _run(f"sqlite:///{Path(tmp) / 'bench.sqlite'}", f"{tmp}/art-sqlite")
        pg = os.environ.get("COEXIST_BENCH_POSTGRES_URL") or os.environ.get(
            "COEXIST_TEST_POSTGRES_URL")
        if pg:
            url, drop = _postgres_database(pg)
            try:
                figures["postgres"] = _run(url, f"{tmp}/art-pg")
            finally:
                drop()
        else:
            figures["postgres"] = "skipped: set COEXIST_BENCH_POSTGRES_URL"
    targets = {"list_p50_ms_max": 5.0, "cold_load_p50_ms_max": 10.0}
    write_result("store", figures, targets=targets)
    for backend, f in figures.items():
        if isinstance(f, dict):
            print(f"{backend}: register {f['register']['versions_per_s']:.0f} versions/s; "
                  f"list p50 {f['list']['env_kind_goal_50']['p50_ms']:.2f} ms (filtered), "
                  f"{f['list']['deep_page_50']['p50_ms']:.2f} ms (deep page); cold load p50 "
                  f"{f['cold_load']['load_verify_build']['p50_ms']:.2f} ms")


if __name__ == "__main__":
    main()
