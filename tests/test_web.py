"""The web pages in a real headless Chromium (Debian's package, driven by Playwright) against a
real ``brass up``: they load with no console errors, and each app does what a person would try.

Chromium is found at ``BRASS_TEST_CHROMIUM`` or on the PATH; without it these tests are skipped,
except under ``CI=true``, where that is a failure (``.ci/run`` installs it)."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import BrassUp

pytestmark = pytest.mark.slow

CHROMIUM = os.environ.get("BRASS_TEST_CHROMIUM") or shutil.which("chromium")
PAGES = ["/", "/apps/kinematics", "/apps/grasping", "/services", "/docs"]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    up = BrassUp(tmp_path_factory.mktemp("web") / "data")
    try:
        yield up.url
    finally:
        assert up.stop() == 0, up.output


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if CHROMIUM is None:
        if os.environ.get("CI") == "true":
            pytest.fail("no chromium to run the browser tests (apt-get install chromium)")
        pytest.skip("no chromium: the browser tests are not run (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        launched = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield launched
        launched.close()


class Page:
    """A page and the console errors it logged."""

    def __init__(self, browser: Any, url: str) -> None:
        self.page = browser.new_page(viewport={"width": 1280, "height": 1000})
        self.errors: list[str] = []
        self.page.on(
            "console", lambda m: m.type == "error" and self.errors.append(f"console: {m.text}")
        )
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.url = url

    def open(self, path: str) -> Page:
        self.page.goto(self.url + path)
        if path.startswith("/apps/"):
            self.until("document.body.dataset.ready === '1'")
        return self

    def until(self, expression: str, timeout_s: float = 30) -> Any:
        """Poll ``expression`` in the page until it is truthy (evaluate, not eval: the
        pages' Content-Security-Policy forbids eval, which wait_for_function needs)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = self.page.evaluate(expression)
            if value:
                return value
            time.sleep(0.03)
        raise AssertionError(f"{expression} still false after {timeout_s} s")

    def js(self, expression: str) -> Any:
        return self.page.evaluate(expression)

    def click_canvas(self, selector: str, points: list[tuple[float, float]]) -> None:
        """Click at canvas coordinates (the canvas may be drawn scaled)."""
        box = self.page.locator(selector).bounding_box()
        width = self.js(f"document.querySelector({selector!r}).width")
        height = self.js(f"document.querySelector({selector!r}).height")
        for x, y in points:
            self.page.mouse.click(
                box["x"] + x * box["width"] / width, box["y"] + y * box["height"] / height
            )


def test_every_page_loads_without_console_errors(browser: Any, site: str, tmp_path: Path):
    page = Page(browser, site)
    for path in PAGES:
        page.open(path)
        if path == "/docs":
            page.page.wait_for_selector(".opblock")
        page.page.screenshot(path=str(tmp_path / f"{path.strip('/').replace('/', '-')}.png"))
        assert page.errors == [], (path, page.errors)
    # Nothing is fetched from another origin, and pages cannot be framed.
    answer = httpx.get(site + "/apps/grasping")
    assert "script-src 'self'" in answer.headers["Content-Security-Policy"]
    assert answer.headers["X-Frame-Options"] == "DENY"


def test_the_catalogue_is_html_for_browsers_and_json_for_clients(browser: Any, site: str):
    page = Page(browser, site).open("/services")
    text = page.page.locator("main").inner_text()
    for name in ("example/Echo", "example/Kinematics", "example/Trajopt", "example/Grasping"):
        assert name in text
    assert "curl -s" in text and "brass.connect(" in text and "forwardKinematics" in text
    assert page.page.locator("a:has-text('Try it')").count() > 10
    as_json = httpx.get(site + "/services").json()
    assert {s["name"] for s in as_json["services"]} >= {"example/Echo", "example/Grasping"}


def test_kinematics_drag_a_joint_click_a_target_and_plan_around_a_box(browser: Any, site: str):
    page = Page(browser, site).open("/apps/kinematics")
    assert page.js("window.brassKinematics.robot") == "robots/PlanarArm"
    before = page.js("window.brassKinematics.tip")
    page.page.locator("#joints input").first.fill("1.2")  # drag joint 1
    page.until(f"Math.abs(window.brassKinematics.tip.heading - {before['heading']}) > 1")
    tip = page.js("window.brassKinematics.tip")
    assert abs(tip["x"] - before["x"]) > 0.3 and abs(tip["y"] - before["y"]) > 0.3
    # A click on a reachable target: IK moves the arm there; far away: "unreachable".
    page.js("window.brassTarget(0.5, 0.3, 'position')")
    page.until("document.getElementById('ik').dataset.result === 'reached'")
    page.until(
        "Math.hypot(window.brassKinematics.tip.x - 0.5, window.brassKinematics.tip.y - 0.3) < 1e-3"
    )
    page.js("window.brassTarget(3, 3, 'position')")
    page.until("document.getElementById('ik').dataset.result === 'unreachable'")
    assert "unreachable" in page.page.locator("#ik").inner_text()
    # A goal on the other side of a box (drawn by a shift-drag), then Plan.
    page.page.check("#as-goal")
    page.js("window.brassTarget(-0.5, 0.4, 'position')")
    page.until("window.brassKinematics.goal")
    canvas = page.page.locator("#scene").bounding_box()
    start, end = page.js(  # the box's corners, metres to canvas pixels
        "(() => { const s = window.brassKinematics.view, c = document.getElementById('scene');"
        " const h = c.height / 2;"
        " const px = (x, y) => [c.width / 2 + (x / s) * h, h - (y / s) * h];"
        " return [px(-0.1, 0.75), px(0.1, 0.55)]; })()"
    )
    scale = canvas["width"] / 720
    page.page.keyboard.down("Shift")
    page.page.mouse.move(canvas["x"] + start[0] * scale, canvas["y"] + start[1] * scale)
    page.page.mouse.down()
    page.page.mouse.move(canvas["x"] + end[0] * scale, canvas["y"] + end[1] * scale)
    page.page.mouse.up()
    page.page.keyboard.up("Shift")
    obstacles = page.js("window.brassKinematics.obstacles")
    assert len(obstacles) == 1 and abs(obstacles[0]["x"]) < 0.02, obstacles
    page.page.click("#plan")
    page.until("document.getElementById('plan-status').dataset.collisionFree", 60)
    assert page.js("window.brassKinematics.plan.collision_free") is True
    path = page.js("window.brassKinematics.path")
    o = obstacles[0]
    inside = [
        p for p in path if abs(p[0] - o["x"]) < o["w"] / 2 and abs(p[1] - o["y"]) < o["h"] / 2
    ]
    assert len(path) == 30 and inside == []
    assert page.errors == []


def test_kinematics_shows_a_service_error_with_its_field(browser: Any, site: str):
    page = Page(browser, site).open("/apps/kinematics")
    page.js("window.brassTarget(NaN, 0.3, 'position')")  # NaN becomes null in JSON
    page.until("!document.getElementById('error').hidden")
    assert page.js("document.getElementById('error').dataset.field") == "position"


def test_grasping_draw_analyse_simulate_cancel_and_a_bad_polygon(browser: Any, site: str):
    page = Page(browser, site).open("/apps/grasping")
    page.click_canvas("#part", [(150, 400), (400, 400), (400, 150), (150, 150)])
    assert len(page.js("window.brassGrasping.polygon")) == 4
    page.page.click("#analyse")
    page.until("window.brassGrasping.status === 'done'", 90)
    assert page.js("window.brassGrasping.progress") == 1
    assert page.page.locator("#grasps tr").count() > 1  # a header and the grasps
    qualities = page.js("window.brassGrasping.grasps.map(g => g.quality)")
    assert qualities == sorted(qualities, reverse=True) and qualities[0] > 0.5
    page.until("!document.getElementById('whiskers').hidden", 60)
    page.page.click("#simulate")
    page.until("window.brassGrasping.successRate !== null", 90)
    assert 0 <= page.js("window.brassGrasping.successRate") <= 1
    # Cancel a long analysis: the remote call is cancelled.
    page.page.fill("#perturbations", "50000")
    page.page.click("#analyse")
    page.until(
        "window.brassGrasping.status === 'running' || window.brassGrasping.status === 'queued'"
    )
    page.page.click("#cancel")
    page.until("window.brassGrasping.status === 'cancelled'", 60)
    assert "CallCancelled" in page.page.locator("#error").inner_text()
    assert page.errors == []
    # Two vertices: the service's error, naming the polygon.
    page.page.click("#clear")
    page.click_canvas("#part", [(150, 400), (400, 400)])
    page.page.fill("#perturbations", "100")
    page.page.click("#analyse")
    page.until("window.brassGrasping.status === 'failed'", 60)
    assert page.js("document.getElementById('error').dataset.field") == "polygon"
    # A part from parts/brackets.
    page.page.select_option("#parts", "L_bracket.json")
    page.until("window.brassGrasping.polygon.length === 6")


def test_the_api_explorer_tries_a_call(browser: Any, site: str):
    page = Page(browser, site).open("/docs")
    page.page.wait_for_selector(".opblock")
    operation = page.page.locator("[id$='-example_Echo_echo']")
    operation.locator(".opblock-summary").click()
    operation.locator("textarea.body-param__text").fill('{"value": {"hello": [1, 2]}}')
    operation.locator("button.execute").click()
    status = operation.locator(".live-responses-table tbody .response-col_status").first
    status.wait_for()
    assert status.inner_text().strip().startswith("200")
    assert '"hello"' in operation.locator(".live-responses-table .microlight").first.inner_text()
    assert page.errors == []
