"""A toy store with random-weight policies for every kind, an engine over it, and a real
`coexist serve` process over one."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
from service.process import free_port, spawn_serve, wait_ready
from tests.service.helpers import populate


@pytest.fixture
def toy_store(tmp_path: Path) -> Iterator[PolicyStore]:
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'svc.sqlite'}", str(tmp_path / "art"),
                             check_schema=False)
    store.upgrade()
    populate(store)
    yield store
    store.close()


@pytest.fixture
def engine(toy_store: PolicyStore) -> Iterator[Engine]:
    eng = Engine(toy_store, ServiceSettings(reload_interval_s=0.05))
    yield eng
    eng.stop()


@pytest.fixture
def serve_process(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, int, PolicyStore]]:
    """A real `coexist serve` over a toy store: (process, REST base URL, gRPC port, store)."""
    url, root = f"sqlite:///{tmp_path / 's.sqlite'}", str(tmp_path / "art")
    store = PolicyStore.open(url, root, check_schema=False)
    store.upgrade()
    populate(store)
    port, grpc_port = free_port(), free_port()
    env = {"COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": root,
           "COEXIST_RELOAD_INTERVAL_S": "0.2", "COEXIST_MAX_BATCH": "4000"}
    proc = spawn_serve(port, grpc_port, env=env, extra=["--grace", "5"])
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
    except RuntimeError:
        proc.kill()
        raise
    try:
        yield proc, base, grpc_port, store
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        store.close()
