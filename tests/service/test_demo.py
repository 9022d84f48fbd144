"""`make demo` runs end to end (in a temporary directory) and leaves a store that verifies, but for
the byte it tampers with on purpose."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from policy_store.store import PolicyStore


def test_demo_runs_and_leaves_an_inspectable_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("COEXIST_DEMO_DIR", str(tmp_path / "demo"))
    monkeypatch.setenv("COEXIST_DEMO_KEEP_SERVING", "0")
    import importlib

    import service.demo as demo

    importlib.reload(demo)  # ROOT is read from the environment at import
    demo.main()
    out = capsys.readouterr().out
    assert "registered cooking/task/tomato_lettuce@2" in out
    assert re.search(r"checked \d+ versions: 1 problem\(s\)", out)  # the zoo's, plus three
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("step  action"))
    steps = [line.split() for line in lines[header + 1 : header + 31]]
    assert [int(s[0]) for s in steps] == list(range(30))  # thirty blended steps came back
    assert all(0.0 <= float(s[2]) <= 1.0 for s in steps)
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'demo' / 'store.sqlite'}",
                             str(tmp_path / "demo" / "artifacts"))
    assert store.resolve("cooking/task/tomato_lettuce", "production").number == 2
    assert [ref for ref, _ in store.verify().problems] == ["cooking/task/tomato_lettuce@2"]
    store.close()
