"""The REST adapter (FastAPI): parse, call the engine, encode — nothing else."""

from service.rest.app import create_app

__all__ = ["create_app"]
