"""The layout: the packages keep the import contracts of .importlinter (the product's layering),
and in the tests shared fixtures live in conftest.py files and shared code in helper modules, so
no test module imports another test module or a conftest (pytest finds those)."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


def _imports_of_test_modules(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                 else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tests"):
            names += [f"{node.module}.{a.name}" for a in node.names]  # `from tests.x import test_y`
        for name in names:
            last = name.rsplit(".", 1)[-1]
            if name.startswith("tests") and (last.startswith("test_") or last == "conftest"):
                found.append(f"{path.name}:{node.lineno} imports {name}")
    return found


def test_no_test_module_imports_another_test_module_or_a_conftest() -> None:
    problems = [p for path in sorted(TESTS.rglob("*.py")) for p in _imports_of_test_modules(path)]
    assert problems == []


def test_the_check_finds_such_imports(tmp_path: Path) -> None:
    bad = tmp_path / "test_probe.py"
    bad.write_text("from tests.trainer.test_restart import RULE\nfrom tests.service import test_engine\n"
                   "import tests.conftest\nfrom tests.service.helpers import populate\n")
    assert [p.split(" imports ")[1] for p in _imports_of_test_modules(bad)] == [
        "tests.trainer.test_restart", "tests.service.test_engine", "tests.conftest"]


def test_the_import_contracts_hold() -> None:
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if lint is None:
        pytest.skip("import-linter (the dev extra) is not installed")
    done = subprocess.run([lint], capture_output=True, text=True, cwd=TESTS.parent, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "Contracts: 5 kept, 0 broken." in done.stdout


def _forbidden(contract: str) -> set[str]:
    import configparser

    config = configparser.ConfigParser()
    config.read(TESTS.parent / ".importlinter")
    return set(config[f"importlinter:contract:{contract}"]["forbidden_modules"].split())


@pytest.mark.parametrize("contract", ["envs-stand-alone", "service-uses-the-env-registry"])
def test_the_trainer_contracts_name_every_trainer_module_but_the_env_registry(contract: str) -> None:
    # Both contracts list the trainer's modules one by one (all but trainer.envs): a new module
    # missing from the list would be outside the layering without anyone noticing.
    trainer = TESTS.parent / "trainer"
    modules = {f"trainer.{p.stem}" for p in trainer.glob("*.py") if p.stem != "__init__"}
    modules |= {f"trainer.{p.parent.name}" for p in trainer.glob("*/__init__.py") if p.parent.name != "envs"}
    listed = {m for m in _forbidden(contract) if m.startswith("trainer.")}
    assert modules - listed == set(), f"add them to [{contract}] in .importlinter"
    assert listed - modules == set(), "these are gone: remove them from .importlinter"


def test_the_trainer_may_use_only_the_service_clients() -> None:
    # The contract lists what the trainer may not import; every service module is either there
    # or one of the clients it may use.
    service = TESTS.parent / "service"
    modules = {f"service.{p.stem}" for p in service.glob("*.py") if p.stem != "__init__"}
    modules |= {f"service.{p.parent.name}" for p in service.glob("*/__init__.py")}
    clients = {"service.blending", "service.client", "service.errors", "service.schema", "service.grpc"}
    forbidden = _forbidden("trainer-uses-the-service-clients")
    assert modules - clients - forbidden == set(), "add them to .importlinter or to the clients here"
    assert {m for m in forbidden if m.count(".") == 1} - modules == set(), "gone: remove them"
