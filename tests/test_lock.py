"""The lock (requirements.lock.txt): it agrees with pyproject.toml, and what `make install`
installed is exactly what it pins.

`make lock` writes the lock with uv from every extra of pyproject.toml; `make install` installs
with it as pip constraints. The checks here read both files; each is also run on a deliberately
broken copy, so that it is seen to fail.
"""

from __future__ import annotations

import importlib.metadata
import re
import sysconfig
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest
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


def _installed() -> dict[str, str]:
    """The distributions installed into this environment's site-packages (not what an imported
    package put on sys.path: Ray adds its vendored psutil and colorama)."""
    places = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    return {canonicalize_name(d.metadata["Name"]): d.version
            for d in importlib.metadata.distributions(path=places)}


@pytest.fixture(scope="module")
def pyproject() -> dict:
    return tomllib.loads(PYPROJECT.read_text())


@pytest.fixture(scope="module")
def pins() -> dict[str, Pin]:
    return parse_lock(LOCK.read_text())


def test_the_lock_pins_every_requirement_of_every_extra(pyproject: dict, pins: dict[str, Pin]) -> None:
    assert lock_disagreements(pyproject, pins) == []
    assert LOCK.read_text().splitlines()[1].strip() == "#    make lock"
    assert pins["torch"].version == "2.13.0"
    assert len(pins) > 100  # transitive packages too, not only the direct ones


def test_a_requirement_the_lock_does_not_have_is_found(pyproject: dict, pins: dict[str, Pin]) -> None:
    changed = tomllib.loads(PYPROJECT.read_text())
    changed["project"]["optional-dependencies"]["serve"].append("redis>=5")
    assert lock_disagreements(changed, pins) == ["redis>=5 is not in the lock"]


def test_a_bound_that_excludes_the_locked_version_is_found(pins: dict[str, Pin]) -> None:
    changed = tomllib.loads(PYPROJECT.read_text())
    deps = changed["project"]["dependencies"]
    deps[[d.startswith("numpy") for d in deps].index(True)] = "numpy<1.20"
    assert lock_disagreements(changed, pins) == [
        f"numpy<1.20 does not admit the locked numpy=={pins['numpy'].version}"]


def test_a_dependency_dropped_from_pyproject_is_found_stale_in_the_lock(pins: dict[str, Pin]) -> None:
    changed = tomllib.loads(PYPROJECT.read_text())
    changed["project"]["optional-dependencies"]["dev"].remove(
        next(d for d in changed["project"]["optional-dependencies"]["dev"] if d.startswith("selenium")))
    problems = lock_disagreements(changed, pins)
    assert problems == [f"selenium=={pins['selenium'].version} is locked, but nothing requires it any more"]


def test_the_build_backend_is_the_locked_setuptools(pins: dict[str, Pin]) -> None:
    changed = tomllib.loads(PYPROJECT.read_text())
    changed["build-system"]["requires"] = ["setuptools>=68"]
    assert lock_disagreements(changed, pins) == [
        "the build backend setuptools>=68 is not pinned at the lock's version"]


def test_every_installed_distribution_is_at_its_locked_version(pins: dict[str, Pin]) -> None:
    installed = _installed()
    assert install_disagreements(installed, pins) == []
    assert installed["torch"].startswith("2.13.0") and "+cpu" in installed["torch"]
    # `make test` installs every extra: a few of each role, at the lock's versions
    for name in ("fastapi", "grpcio", "pettingzoo", "matplotlib", "psycopg", "ray", "pytest", "uv"):
        assert installed[name] == pins[name].version, name


def test_an_installed_version_other_than_the_locked_one_is_found(pins: dict[str, Pin]) -> None:
    installed = _installed() | {"fastapi": "0.1.0", "left-over-package": "1.0"}
    assert install_disagreements(installed, pins) == [
        f"fastapi 0.1.0 is installed, the lock says {pins['fastapi'].version}",
        "left-over-package 1.0 is installed but not locked",
    ]


def test_the_generated_grpc_code_is_from_the_locked_grpcio_tools(pins: dict[str, Pin]) -> None:
    generated = ROOT / "service" / "grpc" / "_generated" / "coexist" / "v1"
    for path in sorted(generated.glob("*_pb2_grpc.py")):
        assert f"GRPC_GENERATED_VERSION = '{pins['grpcio-tools'].version}'" in path.read_text(), path
