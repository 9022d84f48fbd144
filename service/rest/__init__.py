"""The REST adapter (FastAPI): parse, call the engine, encode — nothing else.

Routers per area (``app``: the per-step endpoints; ``registry``: the store's API), request and
response models (``models``, ``registry_models``), binary tensors (``binary``). It imports the
engine, the store, the schema, auth and errors of the service; nothing of the trainer.
"""

from service.rest.app import create_app

__all__ = ["create_app"]
