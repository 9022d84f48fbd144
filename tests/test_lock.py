"""The lock (requirements.lock.txt): it agrees with pyproject.toml, and what `make install`
installed is exactly what it pins.

`make lock` writes the lock with uv from every extra of pyproject.toml; `make install` installs
with it as pip constraints. The checks here read both files; each is also run on a deliberately
broken copy, so that it is seen to fail.
"""

from __future__ import annotations

import tomllib

import pytest

from tests.lockfile import (
    LOCK,
    PYPROJECT,
    ROOT,
    Pin,
    install_disagreements,
    installed,
    lock_disagreements,
    parse_lock,
)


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
    present = installed()
    assert install_disagreements(present, pins) == []
    assert present["torch"].startswith("2.13.0") and "+cpu" in present["torch"]
    # `make test` installs every extra: a few of each role, at the lock's versions
    for name in ("fastapi", "grpcio", "pettingzoo", "matplotlib", "psycopg", "ray", "pytest", "uv"):
        assert present[name] == pins[name].version, name


def test_an_installed_version_other_than_the_locked_one_is_found(pins: dict[str, Pin]) -> None:
    present = installed() | {"fastapi": "0.1.0", "left-over-package": "1.0"}
    assert install_disagreements(present, pins) == [
        f"fastapi 0.1.0 is installed, the lock says {pins['fastapi'].version}",
        "left-over-package 1.0 is installed but not locked",
    ]


def test_the_generated_grpc_code_is_from_the_locked_grpcio_tools(pins: dict[str, Pin]) -> None:
    generated = ROOT / "service" / "grpc" / "_generated" / "coexist" / "v1"
    for path in sorted(generated.glob("*_pb2_grpc.py")):
        assert f"GRPC_GENERATED_VERSION = '{pins['grpcio-tools'].version}'" in path.read_text(), path
