"""A zoo exported from one store imports into another: same weights, lineage re-pointed, aliases set,
every digest checked first, and a second import changes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from policy_store.errors import ArtifactIntegrityError
from policy_store.store import PolicyStore
from policy_store.zoo import export_zoo, import_zoo
from service.cli import app
from tests.policy_store.helpers import toy_spec, toy_weights


def test_round_trip(store: PolicyStore, tmp_path: Path) -> None:
    store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t")
    task = store.register("toy", "task", "red", toy_weights(seed=2), toy_spec(), actor="t",
                          aliases=["production"], metadata={"seed": 2})
    store.register("toy", "interaction", "red", toy_weights("interaction", 3), toy_spec("interaction"),
                   actor="t", aliases=["production"], trained_against=[task.ref])
    store.register("toy", "task", "blue", toy_weights(seed=4), toy_spec(), actor="t")  # not aliased
    manifest = export_zoo(store, tmp_path / "zoo")
    assert sorted(v["ref"] for v in manifest["versions"]) == ["toy/interaction/red@1", "toy/task/red@2"]

    target = PolicyStore.open(f"sqlite:///{tmp_path / 'target.sqlite'}", str(tmp_path / "t-art"),
                              check_schema=False)
    target.upgrade()
    report = import_zoo(target, tmp_path / "zoo", actor="importer")
    assert report.new == 2 and report.environments == 1
    assert report.mapping == {"toy/task/red@2": "toy/task/red@1",
                              "toy/interaction/red@1": "toy/interaction/red@1"}
    inter = target.resolve("toy/interaction/red", "production")
    assert inter.trained_against == ("toy/task/red@1",)  # re-pointed at the target's number
    moved = target.resolve("toy/task/red", "production")
    assert moved.digest == task.digest and moved.metadata["seed"] == 2
    assert moved.metadata["imported_from"] == "toy/task/red@2"
    assert target.verify().ok
    again = import_zoo(target, tmp_path / "zoo", actor="importer")
    assert again.new == 0 and len(target.list_versions(limit=100).items) == 2
    target.close()


def test_a_damaged_zoo_imports_nothing(store: PolicyStore, tmp_path: Path) -> None:
    store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t", aliases=["production"])
    export_zoo(store, tmp_path / "zoo")
    blob = next((tmp_path / "zoo" / "artifacts").iterdir())
    blob.write_bytes(blob.read_bytes()[:-1] + b"\x00")
    target = PolicyStore.open(f"sqlite:///{tmp_path / 't.sqlite'}", str(tmp_path / "t-art"),
                              check_schema=False)
    target.upgrade()
    with pytest.raises(ArtifactIntegrityError, match="does not match the manifest"):
        import_zoo(target, tmp_path / "zoo", actor="i")
    assert target.list_environments() == [] and target.list_versions().items == ()
    target.close()


def test_cli_export_import(store: PolicyStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t", aliases=["production"])
    runner = CliRunner()
    out = runner.invoke(app, ["store", "export", str(tmp_path / "z"), "--database-url", store.url,
                              "--artifact-root", store.artifacts.describe()])
    assert out.exit_code == 0 and "exported 1 versions" in out.output
    assert json.loads((tmp_path / "z" / "manifest.json").read_text())["format"] == "coexist.zoo/1"
    monkeypatch.setenv("COEXIST_DATABASE_URL", f"sqlite:///{tmp_path / 'c.sqlite'}")
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", str(tmp_path / "c-art"))
    assert runner.invoke(app, ["store", "upgrade"]).exit_code == 0
    done = runner.invoke(app, ["store", "import", str(tmp_path / "z")])
    assert done.exit_code == 0 and "imported 1 versions (1 new)" in done.output
    missing = runner.invoke(app, ["store", "import", str(tmp_path / "nowhere")])
    assert missing.exit_code == 1 and "no readable manifest.json" in missing.output


def test_a_glob_alias_exports_every_training_seed_at_once(store: PolicyStore, tmp_path: Path) -> None:
    """`--alias 'seed-*'`: one export carries every seed's version of a policy forward."""
    for seed in range(3):
        store.register("toy", "task", "red", toy_weights(seed=10 + seed), toy_spec(), actor="t",
                       aliases=[f"seed-{seed}"], metadata={"seed": seed})
    store.register("toy", "task", "red", toy_weights(seed=20), toy_spec(), actor="t",
                   aliases=["production"])
    manifest = export_zoo(store, tmp_path / "seeds", alias="seed-*")
    assert manifest["alias"] == "seed-*"
    assert sorted(v["ref"] for v in manifest["versions"]) == ["toy/task/red@1", "toy/task/red@2",
                                                              "toy/task/red@3"]
    target = PolicyStore.open(f"sqlite:///{tmp_path / 'target.sqlite'}", str(tmp_path / "t-art"),
                              check_schema=False)
    target.upgrade()
    assert import_zoo(target, tmp_path / "seeds", actor="importer").new == 3
    assert [target.resolve("toy/task/red", f"seed-{s}").metadata["seed"] for s in range(3)] == [0, 1, 2]
    target.close()
    # Several aliases (the CLI's repeated --alias): what any of them points at, once each.
    store.set_alias("toy/task/red", "sb3", 2, actor="t")
    both = export_zoo(store, tmp_path / "both", alias=["seed-*", "production", "sb3"])
    assert both["alias"] == ["seed-*", "production", "sb3"]
    assert sorted(v["ref"] for v in both["versions"]) == ["toy/task/red@1", "toy/task/red@2",
                                                          "toy/task/red@3", "toy/task/red@4"]
    runner = CliRunner()
    out = runner.invoke(app, ["store", "export", str(tmp_path / "cli"), "--alias", "seed-1",
                              "--alias", "production", "--database-url", store.url,
                              "--artifact-root", store.artifacts.describe()])
    assert out.exit_code == 0 and "exported 2 versions" in out.output
    with pytest.raises(ValueError, match="at least one alias"):
        export_zoo(store, tmp_path / "none", alias=[])
