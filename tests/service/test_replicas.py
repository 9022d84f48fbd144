"""Several engines sharing one store (PostgreSQL for real replicas) all follow an alias move."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
from service.schema import ActRequest
from tests.service.helpers import populate


def test_replicas_on_one_store_follow_a_move_within_two_seconds(database_url: str, tmp_path: Path) -> None:
    root = str(tmp_path / "shared-artifacts")
    operator = PolicyStore.open(database_url, root, check_schema=False)
    operator.upgrade()
    populate(operator)
    replicas = [Engine(PolicyStore.open(database_url, root), ServiceSettings(reload_interval_s=0.1))
                for _ in range(3)]
    request = ActRequest("toy", "red", np.zeros(18, dtype=np.float32))
    try:
        for r in replicas:
            r.start()
            assert r.act(request).versions["task"] == "toy/task/red@1"
        operator.set_alias("toy/task/red", "production", 2, actor="op")
        moved = time.monotonic()
        pending = set(range(len(replicas)))
        while pending:
            pending = {i for i in pending if replicas[i].act(request).versions["task"] != "toy/task/red@2"}
            assert time.monotonic() - moved < 2.0, f"replicas {pending} still serve @1 after 2 s"
            time.sleep(0.02)
    finally:
        for r in replicas:
            r.stop()
            r.store.close()
        operator.close()
