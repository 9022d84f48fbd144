"""A toy store with random-weight policies for every kind, and an engine over it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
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
