"""Retake the console's screenshots in this directory: runs the browser tests with screenshots on.

    .venv/bin/python docs/console/screenshots.py
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]

if __name__ == "__main__":
    env = {**os.environ, "COEXIST_UI_SCREENSHOTS": str(HERE)}
    sys.exit(subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              "tests/ui/test_console.py"], cwd=REPO, env=env))
