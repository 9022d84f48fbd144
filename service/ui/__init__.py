"""The operator's web console at ``/ui``: store, training curves, evaluations, audit, a live episode.

Server-rendered HTML from Jinja2 templates (``templates/``, package data) with one small
hand-written script (the live episode); charts are SVG drawn on the server. Everything ships in
this package: nothing is fetched from elsewhere at run time.

It imports the engine, the store, the service's errors and auth, and of the trainer only the
environment registry (``trainer.envs``, for the live episodes).
"""

from service.ui.routes import ConsoleSettings, console_router

__all__ = ["ConsoleSettings", "console_router"]
