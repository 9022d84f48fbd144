"""Store configuration from ``COEXIST_*`` variables, read when asked for, never at import time."""

from __future__ import annotations

from pathlib import Path

import platformdirs
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_data_dir() -> Path:
    """The user's data directory for coexist (``~/.local/share/coexist`` on Linux)."""
    return Path(platformdirs.user_data_dir("coexist", appauthor=False))


class StoreSettings(BaseSettings):
    """Where the index and the artifacts live."""

    model_config = SettingsConfigDict(env_prefix="COEXIST_", extra="ignore")

    database_url: str = Field(
        default_factory=lambda: f"sqlite:///{default_data_dir() / 'store.sqlite'}",
        description="SQLAlchemy URL of the index: sqlite:///path (default) or postgresql+psycopg://...",
    )
    artifact_root: Path = Field(
        default_factory=lambda: default_data_dir() / "artifacts",
        description="Directory of the content-addressed artifact store, shared by all replicas.",
    )
