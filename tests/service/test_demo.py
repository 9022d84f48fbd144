"""`make demo` runs end to end (in a temporary directory) and leaves a store that verifies, but for
the byte it tampers with on purpose."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from policy_store.store import PolicyStore


def test_demo_runs_and_leaves_an_inspectable_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("COEXIST_DEMO_DIR", str(tmp_path / "demo"))
    monkeypatch.setenv("COEXIST_DEMO_KEEP_SERVING", "0")
    import service.demo as demo

    demo.main()  # COEXIST_DEMO_DIR is read when the demo runs, not at import
    out = capsys.readouterr().out
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'demo' / 'store.sqlite'}",
                             str(tmp_path / "demo" / "artifacts"))
    # The zoo brings its trained cooking/task/tomato_lettuce versions, one of them "production";
    # the tour registers two more after them, moves "staging" to the second, then tampers with it.
    zoo = json.loads((demo.ZOO / "manifest.json").read_text())
    trained = [v for v in zoo["versions"] if v["ref"].startswith("cooking/task/tomato_lettuce@")]
    zoo_production = [v for v in trained if "production" in v["aliases"]]
    assert len(zoo_production) == 1, "the zoo ships a trained task policy for the robot's recipe"
    tampered = store.resolve("cooking/task/tomato_lettuce", "staging")
    assert tampered.number == len(trained) + 2  # the tour's second registration
    assert f"registered {tampered.ref}" in out
    assert [ref for ref, _ in store.verify().problems] == [tampered.ref]
    # "production" (what the episode is served from) is still the zoo's trained version: the
    # tour's moves, its deprecation and its tampering left it alone.
    served = store.resolve("cooking/task/tomato_lettuce", "production")
    assert served.number <= len(trained) and not served.deprecated
    assert served.digest == zoo_production[0]["digest"]
    assert served.metadata["imported_from"] == zoo_production[0]["ref"]
    assert re.search(r"checked \d+ versions: 1 problem\(s\)", out)  # the zoo's, plus the tour's
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("step  action"))
    steps = []
    for line in lines[header + 1 : header + 31]:
        if not line.split() or not line.split()[0].isdigit():
            break
        steps.append(line.split())
    assert len(steps) >= 10  # blended steps came back (the robot may deliver before the 30th)
    assert [int(s[0]) for s in steps] == list(range(len(steps)))
    assert all(0.0 <= float(s[2]) <= 1.0 for s in steps)
    store.close()
