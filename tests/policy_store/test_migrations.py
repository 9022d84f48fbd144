"""The migrations build exactly the schema the ORM models describe, on each backend."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from policy_store import db
from policy_store.errors import StoreNotMigratedError
from policy_store.models import Base
from policy_store.store import PolicyStore


def test_migrated_schema_matches_the_models(database_url: str) -> None:
    engine = db.make_engine(database_url)
    db.upgrade(engine)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        diff = compare_metadata(ctx, Base.metadata)
    engine.dispose()
    assert diff == []


def test_an_unmigrated_store_says_to_upgrade(database_url: str, tmp_path: Path) -> None:
    with pytest.raises(StoreNotMigratedError, match="coexist store upgrade"):
        PolicyStore.open(database_url, str(tmp_path / "a"))
    store = PolicyStore.open(database_url, str(tmp_path / "a"), check_schema=False)
    assert store.upgrade() == (None, db.head_revision())
    assert store.upgrade() == (db.head_revision(), db.head_revision())  # idempotent
    store.check_schema()
    store.close()
