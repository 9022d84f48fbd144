"""coexist-cogrid: a search-and-rescue grid world from the ``cogrid`` package as a coexist environment.

The environment is registered with coexist under the entry point ``cogrid_rescue``
(group ``coexist.environments``); :func:`coexist_cogrid.env.env` builds it.
"""

from __future__ import annotations

__version__ = "0.1.0"

ENV_NAME = "cogrid_rescue"
"""The name coexist knows the environment by: the entry point's name and ``spec().name``."""

__all__ = ["ENV_NAME", "__version__"]
