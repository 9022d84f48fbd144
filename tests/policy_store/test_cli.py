"""`coexist store ...` end to end on a SQLite file, as an operator types it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from policy_store import db
from service.cli import app
from tests.policy_store.helpers import TOY_ENV, toy_spec, toy_weights


@pytest.fixture
def cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    monkeypatch.setenv("COEXIST_DATABASE_URL", f"sqlite:///{tmp_path / 'cli.sqlite'}")
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", str(tmp_path / "artifacts"))
    monkeypatch.setenv("COEXIST_USER", "operator")
    runner = CliRunner()

    def run(*args: str, code: int = 0) -> str:
        result = runner.invoke(app, ["store", *args])
        assert result.exit_code == code, result.output
        # the deprecated spellings warn on stderr; errors are on stderr too
        return result.stdout if code == 0 else result.output

    return run


def _files(tmp_path: Path, kind: str = "task", seed: int = 0) -> list[str]:
    (tmp_path / f"w{seed}.safetensors").write_bytes(toy_weights(kind, seed))
    (tmp_path / f"spec-{kind}.json").write_text(json.dumps(toy_spec(kind)))
    return ["--weights", str(tmp_path / f"w{seed}.safetensors"),
            "--spec", str(tmp_path / f"spec-{kind}.json")]


def test_operator_workflow(cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    assert f"schema empty -> {db.head_revision()}" in cli("upgrade")
    (tmp_path / "env.json").write_text(json.dumps(TOY_ENV))
    assert "registered environment toy (3 goals)" in cli("envs", "register", "--from-json",
                                                         str(tmp_path / "env.json"))
    assert "toy: 5 actions, 3 goals" in cli("envs")
    (tmp_path / "meta.json").write_text(json.dumps({"seed": 3, "metrics": {"return": 1.5}}))
    out = cli("register", "toy", "task", "red", *_files(tmp_path), "--metadata",
              str(tmp_path / "meta.json"), "--alias", "production")
    assert out.startswith("registered toy/task/red@1 sha256 ")
    cli("register", "toy", "task", "red", *_files(tmp_path, seed=1))
    cli("register", "toy", "interaction", "red", *_files(tmp_path, "interaction"),
        "--trained-against", "toy/task/red@1")

    listing = cli("list", "--env", "toy").splitlines()
    assert [line.split()[0] for line in listing] == [
        "toy/task/red@1", "toy/task/red@2", "toy/interaction/red@1"]
    assert "[production]" in listing[0]
    page = json.loads(cli("list", "--limit", "2", "--json"))
    assert len(page["items"]) == 2 and page["next_token"]
    rest = json.loads(cli("list", "--limit", "2", "--page-token", page["next_token"], "--json"))
    assert [v["number"] for v in rest["items"]] == [1] and rest["next_token"] is None

    shown = json.loads(cli("show", "toy/interaction/red@1", "--json"))
    assert shown["trained_against"] == ["toy/task/red@1"]
    assert shown["registered_by"] == "operator"
    assert json.loads(cli("show", "toy/task/red:production", "--json"))["metadata"]["seed"] == 3

    assert "toy/task/red:production -> 2" in cli("alias", "set", "toy/task/red", "production",
                                                 "2", "--expect", "1")
    assert "points at version 2" in cli("alias", "set", "toy/task/red", "production", "1",
                                        "--expect", "1", code=1)
    assert cli("alias", "resolve", "toy/task/red", "production").strip() == "toy/task/red@2"
    assert "deprecated toy/task/red@2" in cli("deprecate", "toy/task/red@2", "--reason", "bad")
    assert "deprecated" in cli("alias", "resolve", "toy/task/red", "production", code=1)
    cli("alias", "set", "toy/task/red", "production", "1")
    assert "checked 3 versions: 0 problem(s)" in cli("verify")

    trail = cli("audit", "--subject", "toy/task/red:production").splitlines()
    assert [line.split()[3] for line in trail] == [
        "alias.set", "alias.set", "alias.set_rejected", "alias.set"]
    assert trail[1].endswith("1 -> 2") and trail[0].endswith("none -> 1")


def test_cli_errors_are_one_line_and_non_zero(cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    assert "run `coexist store upgrade`" in cli("list", code=1)
    cli("upgrade")
    out = cli("register", "nowhere", "task", "red", *_files(tmp_path), code=1)
    # one error line, after the deprecation warning of this spelling (stderr)
    warning, error = out.strip().splitlines()
    assert warning.startswith("warning: `coexist store register` is deprecated")
    assert error == "error: unknown environment 'nowhere'"
    assert "Traceback" not in out
    (tmp_path / "bad.json").write_text("{not json")
    assert "is not valid JSON" in cli("register", "toy", "task", "red", "--weights",
                                      str(tmp_path / "bad.json"), "--spec",
                                      str(tmp_path / "bad.json"), code=1)
    assert "cannot read weights" in cli("register", "toy", "task", "red", "--weights",
                                        str(tmp_path / "missing"), code=1)
    assert "invalid version number" in cli("show", "toy/task/red@x", code=1)
    assert "name an installed environment" in cli("envs", "register", code=1)


def test_the_policy_commands_of_the_store_warn_and_name_their_replacement(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch
                                                                          ) -> None:
    monkeypatch.setenv("COEXIST_DATABASE_URL", f"sqlite:///{tmp_path / 'cli.sqlite'}")
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", str(tmp_path / "artifacts"))
    runner = CliRunner()
    assert runner.invoke(app, ["store", "upgrade"]).exit_code == 0
    (tmp_path / "env.json").write_text(json.dumps(TOY_ENV))
    assert runner.invoke(app, ["store", "envs", "register", "--from-json", str(tmp_path / "env.json")]
                         ).stderr == ""  # administration: not deprecated
    old = runner.invoke(app, ["store", "register", "toy", "task", "red", *_files(tmp_path)])
    assert old.exit_code == 0 and old.stdout.startswith("registered toy/task/red@1")
    assert "`coexist store register` is deprecated" in old.stderr
    assert "`coexist policies upload`" in old.stderr
    new = runner.invoke(app, ["policies", "upload", "toy", "task", "red", *_files(tmp_path, seed=1)])
    assert new.exit_code == 0 and new.stdout.startswith("registered toy/task/red@2") and new.stderr == ""
    moved = runner.invoke(app, ["store", "alias", "set", "toy/task/red", "production", "2"])
    assert moved.exit_code == 0 and "`coexist policies promote`" in moved.stderr
    shown = runner.invoke(app, ["policies", "show", "toy/task/red:production"])
    assert json.loads(shown.stdout)["number"] == 2
    assert runner.invoke(app, ["policies", "deprecate", "toy/task/red@1"]).exit_code == 0
    listed = runner.invoke(app, ["policies", "list", "--no-deprecated", "--json"])
    assert [v["number"] for v in json.loads(listed.stdout)["items"]] == [2]  # what store list had
    everything = runner.invoke(app, ["policies", "list", "--json"])
    assert [v["number"] for v in json.loads(everything.stdout)["items"]] == [1, 2]
    assert "Deprecated, use `coexist policies upload`" in runner.invoke(app, ["store", "--help"]).stdout
