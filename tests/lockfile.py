"""Reading the lock (requirements.lock.txt) against pyproject.toml and against what is installed:
the helpers of tests/test_lock.py and tests/test_extras.py."""

from __future__ import annotations

import importlib.metadata
import re
import sysconfig
from dataclasses import dataclass, field
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock.txt"
PYPROJECT = ROOT / "pyproject.toml"
PROJECT = "coexist-policies"
# The installer itself: the pip that Python 3.11's venv bundles, never upgraded by `make install`.
NOT_LOCKED = {"pip"}


@dataclass
class Pin:
    version: str
    via: list[str] = field(default_factory=list)


def parse_lock(text: str) -> dict[str, Pin]:
    """name -> its pinned version and what pulled it in (uv's `# via` annotations)."""
    pins: dict[str, Pin] = {}
    current: Pin | None = None
    for line in text.splitlines():
        if m := re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)\s*$", line):
            name = canonicalize_name(m[1])
            assert name not in pins, f"{name} is pinned twice"
            current = pins[name] = Pin(m[2])
        elif current is not None and (m := re.match(r"^\s+#\s+(?:via\s+)?(\S.*)$", line)):
            if m[1].strip() != "via":
                current.via.append(m[1].strip())
        elif line.strip() and not line.lstrip().startswith("#"):
            raise AssertionError(f"a lock line that is not an exact pin: {line!r}")
    return pins


def project_requirements(pyproject: dict) -> list[Requirement]:
    """The base dependencies and every extra's, as written in pyproject.toml."""
    project = pyproject["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project.get("optional-dependencies", {}).values():
        reqs += [Requirement(r) for r in extra]
    return reqs


def lock_disagreements(pyproject: dict, pins: dict[str, Pin]) -> list[str]:
    """Why the lock no longer describes pyproject.toml; empty when it does."""
    env = default_environment()
    problems: list[str] = []
    direct: set[str] = set()
    for req in project_requirements(pyproject):
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        direct.add(name)
        pin = pins.get(name)
        if pin is None:
            problems.append(f"{req} is not in the lock")
        elif not req.specifier.contains(pin.version, prereleases=True):
            problems.append(f"{req} does not admit the locked {name}=={pin.version}")
    for name, pin in pins.items():
        pulled_by_others = [v for v in pin.via if not v.startswith(PROJECT)]
        if name not in direct and not pulled_by_others:
            problems.append(f"{name}=={pin.version} is locked, but nothing requires it any more")
    build = [Requirement(r) for r in pyproject["build-system"]["requires"]]
    for req in build:
        pin = pins.get(canonicalize_name(req.name))
        if pin is None or str(req.specifier) != f"=={pin.version}":
            problems.append(f"the build backend {req} is not pinned at the lock's version")
    return problems


def install_disagreements(installed: dict[str, str], pins: dict[str, Pin]) -> list[str]:
    """Installed distributions that are not at their locked version (a local label such as
    torch's +cpu is the same release)."""
    problems = []
    for name, version in sorted(installed.items()):
        if name in NOT_LOCKED or name == PROJECT:
            continue
        pin = pins.get(name)
        if pin is None:
            problems.append(f"{name} {version} is installed but not locked")
        elif not SpecifierSet(f"=={pin.version}").contains(version, prereleases=True):
            problems.append(f"{name} {version} is installed, the lock says {pin.version}")
    return problems


def installed() -> dict[str, str]:
    """The distributions installed into this environment's site-packages (not what an imported
    package put on sys.path: Ray adds its vendored psutil and colorama)."""
    places = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    return {canonicalize_name(d.metadata["Name"]): d.version
            for d in importlib.metadata.distributions(path=places)}
