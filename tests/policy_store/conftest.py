"""A migrated store with the toy environment, on each backend (``database_url`` is in tests/conftest.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from policy_store.store import PolicyStore
from tests.policy_store.helpers import TOY_ENV


@pytest.fixture
def store(database_url: str, tmp_path: Path) -> Iterator[PolicyStore]:
    """A migrated store with the toy environment registered."""
    s = PolicyStore.open(database_url, str(tmp_path / "artifacts"), check_schema=False)
    s.upgrade()
    s.register_environment(**TOY_ENV, actor="tester")
    yield s
    s.close()
