"""The console end to end: `coexist serve` on loopback, driven by headless Chromium through Selenium.

The store holds a freshly trained tiny plan (particle, with training curves), random-weight cooking
policies and two evaluation reports. Set ``COEXIST_UI_SCREENSHOTS=DIR`` to save a PNG of each page
(``docs/console/screenshots.py`` does, into ``docs/console/``).
"""

from __future__ import annotations

import base64
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.process import free_port, stop, wait_ready
from tests.ui.populate import REPO, populate, store_env

selenium = pytest.importorskip("selenium", reason="selenium is not installed (pip install -e '.[dev]')")
from selenium import webdriver  # noqa: E402
from selenium.common.exceptions import WebDriverException  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support import expected_conditions as ec  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
SHOTS = os.environ.get("COEXIST_UI_SCREENSHOTS")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A populated store and `coexist serve` over it; the base URL and the tokens."""
    root = tmp_path_factory.mktemp("console")
    tokens = populate(root)
    port, grpc_port = free_port(), free_port()
    env = {**store_env(root), "COEXIST_RELOAD_INTERVAL_S": "0.2"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--rest-port", str(port),
         "--grpc-port", str(grpc_port), "--grace", "2", "--log-level", "warning"], env=env, cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc, timeout=60)
    except RuntimeError as exc:
        stop(proc)
        raise AssertionError(f"{exc}:\n{proc.stdout.read().decode() if proc.stdout else ''}") from None
    try:
        yield {"base": base, "tokens": tokens, "root": root}
    finally:
        stop(proc, timeout=15)


@pytest.fixture(scope="module")
def browser() -> Iterator[webdriver.Chrome]:
    """Headless Chromium with a fresh profile; the tests skip, saying why, when it cannot start."""
    if not (os.path.exists(CHROMIUM) and os.path.exists(DRIVER)):
        pytest.skip(f"Chromium is not installed ({CHROMIUM}, {DRIVER}); `make browser` installs it")
    profile = tempfile.mkdtemp(prefix="coexist-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,1000"):
        options.add_argument(flag)
    try:
        driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(DRIVER))
    except WebDriverException as exc:
        shutil.rmtree(profile, ignore_errors=True)
        pytest.skip(f"Chromium did not start: {exc.msg or exc}")
    driver.set_page_load_timeout(30)
    # A click that submits a form returns before the next page is there: look for elements for up
    # to 10 s rather than once (the tests were flaky on a loaded machine without it).
    driver.implicitly_wait(10)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def shot(driver: webdriver.Chrome, name: str) -> None:
    """Save the whole page (beyond the window) as DIR/NAME.png when screenshots are asked for."""
    if not SHOTS:
        return
    Path(SHOTS).mkdir(parents=True, exist_ok=True)
    png = driver.execute_cdp_cmd("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})
    (Path(SHOTS) / f"{name}.png").write_bytes(base64.b64decode(png["data"]))


def submit(driver: webdriver.Chrome, by: str, selector: str) -> None:
    """Click what loads another page (a form button, a link) and wait until it has replaced this one.

    The next page may hold the same selectors as this one (an error box, say): looking for them
    before the old page is gone would find, and then lose, the old ones. The old document is marked
    with a script variable and the wait is for a complete document without it. Selenium's
    ``staleness_of`` is not used: on a loaded machine Chrome answers its probe of the old element
    with "Node with given id does not belong to the document", an unknown error rather than a
    stale-element one, and the wait gave up (CI, 2026-12-12).
    """
    _loaded(driver)
    driver.execute_script("window.__coexistPrevious = true;")
    driver.find_element(by, selector).click()
    WebDriverWait(driver, 20, ignored_exceptions=(WebDriverException,)).until(
        lambda d: d.execute_script(
            "return window.__coexistPrevious === undefined && document.readyState === 'complete';"))


def _loaded(driver: webdriver.Chrome) -> None:
    """Wait until the current document has finished loading. On a loaded machine the next page
    can still be replacing a half-parsed one when a test looks for its elements, and Chrome then
    refuses the click ("Node with given id does not belong to the document")."""
    WebDriverWait(driver, 20, ignored_exceptions=(WebDriverException,)).until(
        lambda d: d.execute_script("return document.readyState") == "complete")


def sign_in(driver: webdriver.Chrome, base: str, secret: str) -> None:
    driver.delete_all_cookies()
    driver.get(f"{base}/ui/login")
    driver.find_element(By.ID, "token").send_keys(secret)
    submit(driver, By.ID, "sign-in")
    WebDriverWait(driver, 10).until(ec.presence_of_element_located((By.CSS_SELECTOR, ".who")))


def test_pages_need_a_token_and_list_the_fresh_policy_with_its_curves(
        served: dict[str, Any], browser: webdriver.Chrome) -> None:
    base, tokens = served["base"], served["tokens"]
    browser.delete_all_cookies()
    browser.get(f"{base}/ui/policies")
    assert "a valid bearer token is required" in browser.find_element(By.CSS_SELECTOR, ".error").text
    shot(browser, "login")
    browser.find_element(By.ID, "token").send_keys("cx_not-a-token")
    submit(browser, By.ID, "sign-in")
    assert "401" in browser.find_element(By.CSS_SELECTOR, ".error").text

    sign_in(browser, base, tokens["reader"])
    assert "particle" in browser.find_element(By.TAG_NAME, "table").text
    shot(browser, "environments")
    browser.get(f"{base}/ui/policies")
    listed = [a.text for a in browser.find_elements(By.CSS_SELECTOR, "a[data-policy]")]
    assert "particle/task/a0" in listed and "particle/interaction/a0" in listed
    shot(browser, "policies")

    submit(browser, By.LINK_TEXT, "particle/interaction/a0")
    lineage = browser.find_element(By.CSS_SELECTOR, "table.versions").text
    assert "particle/task/a0@1" in lineage  # trained against the task policy, as a link
    shot(browser, "lineage")
    submit(browser, By.LINK_TEXT, "particle/task/a0@1")
    charts = browser.find_elements(By.CSS_SELECTOR, "#curves figure.chart")
    titles = [c.get_attribute("data-chart") for c in charts]
    assert {"episode return", "entropy coefficient", "losses"} <= set(titles)
    returns = charts[titles.index("episode return")]
    points = returns.find_element(By.TAG_NAME, "polyline").get_attribute("points") or ""
    assert len(points.split()) == 20  # the tiny plan's 20 task episodes, one point each
    shot(browser, "version")

    browser.get(f"{base}/ui/version/particle/goal_inference@1")
    titles = [c.get_attribute("data-chart") for c in browser.find_elements(By.CSS_SELECTOR, "#curves figure")]
    assert "goal-inference accuracy over episode time" in titles
    shot(browser, "gi-model")

    browser.get(f"{base}/ui/reports")
    columns = browser.find_elements(By.CSS_SELECTOR, ".side-by-side .report")
    shown = [c.get_attribute("data-report") for c in columns]
    assert shown == ["particle-2-agents-rerun", "particle-2-agents"]  # the two latest, newest first
    images = browser.find_elements(By.CSS_SELECTOR, ".report img")
    assert len(images) == 6 and all(browser.execute_script(
        "return arguments[0].complete && arguments[0].naturalWidth > 0", img) for img in images)
    shot(browser, "reports")

    browser.get(f"{base}/ui/audit?action=alias.set&subject=particle/task")
    subjects = {row.find_elements(By.TAG_NAME, "td")[4].text
                for row in browser.find_elements(By.CSS_SELECTOR, "table.audit tbody tr")}
    # The tiny plan's one seed: each task version took the plan's alias and its seed's.
    assert subjects == {f"particle/task/{g}:{a}" for g in ("a0", "e4") for a in ("production", "seed-0")}


def test_plays_ten_steps_of_a_cooking_episode_and_the_weights_change(
        served: dict[str, Any], browser: webdriver.Chrome) -> None:
    sign_in(browser, served["base"], served["tokens"]["reader"])
    browser.get(f"{served['base']}/ui/live")
    browser.get_log("browser")  # reading the log empties it: only this page's messages from here on
    Select(browser.find_element(By.ID, "env")).select_by_visible_text("cooking")
    Select(browser.find_element(By.ID, "method")).select_by_visible_text("entropy")
    browser.find_element(By.ID, "start").click()
    wait = WebDriverWait(browser, 20)
    wait.until(ec.text_to_be_present_in_element((By.ID, "step-count"), "0"))
    assert browser.execute_script("return document.getElementById('frame').naturalWidth") == 288
    seen: list[tuple[str, ...]] = []
    task_weights = []
    for t in range(1, 11):
        browser.find_element(By.ID, "step").click()
        wait.until(ec.text_to_be_present_in_element((By.ID, "step-count"), str(t)))
        cells = browser.find_elements(By.CSS_SELECTOR, "#weights td.weight, #weights td.goal-prob")
        seen.append(tuple(c.text for c in cells))
        task_weights.append(float(browser.find_element(By.ID, "task-weight").text))
        action = browser.find_element(By.CSS_SELECTOR, "td.action[data-agent='agent_0']").text
        assert action in ("stay", "left", "right", "down", "up")
    # One row per goal of the other agent: 7 goal probabilities, a weight for each of the 4 right-room
    # goals that have interaction policies, "–" for the 3 that have none.
    assert all(len(s) == 14 and sum(c == "–" for c in s) == 3 for s in seen)
    assert all(0.0 <= w <= 1.0 for w in task_weights)
    assert len(set(seen)) > 1, "the per-goal weights and goal probabilities never changed"
    errors = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert not errors, errors  # no script error, no failed request
    shot(browser, "live")
    browser.find_element(By.ID, "play").click()
    wait.until(lambda d: int(d.find_element(By.ID, "step-count").text) >= 12)
    browser.find_element(By.ID, "pause").click()
    paused = browser.find_element(By.ID, "step-count").text
    time.sleep(1.0)
    assert browser.find_element(By.ID, "step-count").text == paused


def test_moves_an_alias_with_a_write_token_and_refuses_without(
        served: dict[str, Any], browser: webdriver.Chrome) -> None:
    base, tokens = served["base"], served["tokens"]
    policy = "particle/task/a0"
    sign_in(browser, base, tokens["reader"])
    browser.get(f"{base}/ui/policy/{policy}")
    assert "lacks the write scope" in browser.find_element(By.ID, "read-only").text
    browser.implicitly_wait(0)  # an absence is checked at once
    assert not browser.find_elements(By.ID, "move-alias")
    browser.implicitly_wait(10)
    browser.get(f"{base}/ui/move/{policy}?alias=production&version=2")
    assert "403" in browser.find_element(By.CSS_SELECTOR, ".error").text
    refused = httpx.post(f"{base}/ui/move/{policy}", cookies={"coexist_console": tokens["reader"]},
                         data={"alias": "production", "version": "2", "expected_version": "1", "csrf": "x"})
    assert refused.status_code == 403

    sign_in(browser, base, tokens["writer"])
    browser.get(f"{base}/ui/policy/{policy}")
    Select(browser.find_element(By.ID, "move-alias-name")).select_by_visible_text("production")
    Select(browser.find_element(By.ID, "move-alias-version")).select_by_value("2")
    submit(browser, By.CSS_SELECTOR, "#move-alias button")
    confirm = browser.find_element(By.ID, "confirm-move").text
    assert "from @1" in confirm and "to @2" in confirm
    shot(browser, "move-alias")
    submit(browser, By.ID, "confirm")
    assert "moved production to @2" in browser.find_element(By.ID, "moved").text
    rows = [r.text for r in browser.find_elements(By.CSS_SELECTOR, "table.aliases tbody tr")]
    assert any(r.startswith("production @2") and "token:writer" in r for r in rows), rows
    shot(browser, "policy")
    auth = {"authorization": f"Bearer {tokens['reader']}"}
    resolved = httpx.get(f"{base}/v1/versions/{policy}:production", headers=auth).json()
    assert resolved["number"] == 2

    # Confirming a move after someone else moved the alias is a stale compare-and-set: refused.
    browser.get(f"{base}/ui/move/{policy}?alias=production&version=1")
    moved_meanwhile = httpx.put(f"{base}/v1/policies/{policy}/aliases/production",
                                headers={"authorization": f"Bearer {tokens['writer']}"},
                                json={"version": 1, "expected_version": 2})
    assert moved_meanwhile.status_code == 200
    submit(browser, By.ID, "confirm")
    error = browser.find_element(By.CSS_SELECTOR, ".error").text
    assert "409" in error and "expected version 2" in error
    assert httpx.get(f"{base}/v1/versions/{policy}:production", headers=auth).json()["number"] == 1

    # The audit trail shows the console's move under the writer's name.
    browser.get(f"{base}/ui/audit?subject={policy}:production")
    events = [[td.text for td in row.find_elements(By.TAG_NAME, "td")]
              for row in browser.find_elements(By.CSS_SELECTOR, "table.audit tbody tr")]
    assert ["token:writer", "alias.set", f"{policy}:production", "@1", "@2"] in [e[2:7] for e in events]
    shot(browser, "audit")
