"""The console's templates: shipped as package data, found from the installed package, escaping
every value they print."""

from __future__ import annotations

import fnmatch
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from policy_store.artifacts import encode_safetensors
from policy_store.store import PolicyStore
from service.engine import Engine
from service.rest.app import create_app
from service.ui import charts, templating
from tests.ui.populate import REPO, register_cooking

TEMPLATES = Path(templating.__file__).parent / "templates"
HOSTILE = '<script>alert("x")</script>'


def test_every_template_is_package_data_and_compiles() -> None:
    package_data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    files = sorted(p.relative_to(TEMPLATES.parent).as_posix() for p in TEMPLATES.rglob("*") if p.is_file())
    assert "templates/base.html" in files
    unshipped = [f for f in files if not any(fnmatch.fnmatch(f, g) for g in package_data["service.ui"])]
    assert unshipped == []
    env = templating.environment()  # found through the package (PackageLoader), not a path
    assert sorted(env.list_templates()) == sorted(f.removeprefix("templates/") for f in files)
    for name in env.list_templates():
        env.get_template(name)


def test_autoescaping_is_on_for_every_template() -> None:
    page = templating.render("error.html", title=HOSTILE, who=HOSTILE, active="",
                             error={"status": 400, "title": HOSTILE, "message": HOSTILE, "field": HOSTILE})
    assert "<script>" not in page and page.count("&lt;script&gt;") == 6


def test_a_chart_is_drawn_with_its_gaps() -> None:
    chart = charts.line_chart("a <b>", [0, 1, 2, 3, 4], {"y": [0.0, 1.0, None, 2.0, 3.0]}, x_label="x")
    assert [len(run) for run in chart.series[0].runs] == [2, 2]
    svg = templating.environment().from_string(
        '{% from "chart.html" import chart %}{{ chart(c) }}').render(c=chart)
    assert svg.count("<polyline") == 2 and svg.count("<circle") == 4
    assert 'data-chart="a &lt;b&gt;"' in svg
    assert "no data recorded" in templating.environment().from_string(
        '{% from "chart.html" import chart %}{{ chart(c) }}').render(c=charts.line_chart("e", [], {}))


@pytest.fixture
def hostile(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[TestClient, str]]:
    """A store whose values carry markup: an actor, metadata, a report's scenario."""
    store = PolicyStore.open(f"sqlite:///{tmp_path / 's.sqlite'}", str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    register_cooking(store)
    first = store.load("cooking/task/cucumber_onion@1")
    store.register("cooking", "task", "cucumber_onion",
                   encode_safetensors({k: v + np.float32(1e-3) for k, v in first.tensors.items()}),
                   first.version.spec, actor=HOSTILE, metadata={HOSTILE: HOSTILE})
    (tmp_path / "reports" / "run").mkdir(parents=True)
    (tmp_path / "reports" / "run" / "results.json").write_text(
        '{"scenario": {"env": "<script>e</script>"}, "summary": {"<script>m</script>": {"episodes": 1}}}')
    monkeypatch.setenv("COEXIST_REPORTS_DIR", str(tmp_path / "reports"))
    secret = store.create_token("w", ["read", "write"], actor="t")[1]
    try:
        with TestClient(create_app(Engine(store))) as client:
            yield client, secret
    finally:
        store.close()


@pytest.mark.parametrize("path", [
    "/ui/policy/cooking/task/cucumber_onion?moved=<script>alert(1)</script>",
    "/ui/version/cooking/task/cucumber_onion@2",
    "/ui/audit?subject=\"><script>alert(1)</script>",
    "/ui/move/cooking/task/cucumber_onion?alias=<script>a</script>&version=2",
    "/ui/reports",
    "/ui/login?next=/ui/\"><script>alert(1)</script>",
])
def test_a_value_holding_markup_is_escaped_on_every_page(hostile: tuple[TestClient, str], path: str) -> None:
    client, secret = hostile
    page = client.get(path, headers={"authorization": f"Bearer {secret}"})
    assert page.status_code == 200, page.text
    assert "&lt;script&gt;" in page.text
    assert "<script>" not in page.text  # the live page's is the only script tag, with a src
