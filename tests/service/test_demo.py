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
    store = PolicyStore.open(f"sqlite:///{tmp_path / 'demo' / 'store.sqlite'}",
                             str(tmp_path / "demo" / "artifacts"))
    # The tour registers two versions after whatever the zoo brought, moves "staging" to the
    # second, then tampers with it; "production" (what the episode is served from) is untouched.
    tampered = store.resolve("cooking/task/tomato_lettuce", "staging")
    assert f"registered {tampered.ref}" in out
    assert [ref for ref, _ in store.verify().problems] == [tampered.ref]
    served = store.resolve("cooking/task/tomato_lettuce", "production")
    assert served.number == tampered.number - 2 or served.number > tampered.number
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
