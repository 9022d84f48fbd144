"""The install extras by role (pyproject.toml), and what a command says when its extra is missing.

The base install is the store and the ``coexist`` command. A serving replica installs ``serve``,
a training machine ``train``: a command of another role then fails with a message naming the
extra to install, not with a traceback.
"""

from __future__ import annotations

# extra -> the top-level modules it brings that coexist imports
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "serve": ("fastapi", "starlette", "uvicorn", "orjson", "prometheus_client", "grpc",
              "grpc_health", "grpc_reflection", "google", "httpx", "multipart"),
    "train": ("pettingzoo", "gymnasium", "lbforaging", "PIL", "matplotlib"),
    "compiled": ("onnxruntime", "onnx"),
    "postgres": ("psycopg",),
    "distributed": ("ray",),
}


def extra_for(exc: ModuleNotFoundError) -> str | None:
    """The extra that would have installed the module ``exc`` found missing, if it is one of ours."""
    top = (exc.name or "").split(".")[0]
    for extra, modules in EXTRA_MODULES.items():
        if top in modules:
            return extra
    return None


def missing_extra_message(exc: ModuleNotFoundError) -> str | None:
    """One line for the user when ``exc`` means an extra is not installed; None otherwise."""
    extra = extra_for(exc)
    if extra is None:
        return None
    return (f"this needs the {extra!r} extra, which is not installed (no module {exc.name!r}): "
            f"pip install 'coexist-policies[{extra}]'")
