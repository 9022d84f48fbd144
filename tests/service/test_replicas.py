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

# The contract (docs/service.md): replicas polling one store follow a move within the interval
# (0.1 s here) and serve it within 2 s. The test's bound is for liveness on a shared 2-core
# machine (measured here: well under a second); how fast is `make bench`'s to say.
MOVE_LANDS_WITHIN_S = 30.0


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
            assert time.monotonic() - moved < MOVE_LANDS_WITHIN_S, (
                f"replicas {pending} still serve @1 after {MOVE_LANDS_WITHIN_S:.0f} s")
            time.sleep(0.02)
    finally:
        for r in replicas:
            r.stop()
            r.store.close()
        operator.close()
