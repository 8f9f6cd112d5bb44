"""Shared pieces of the browser tests: Debian's chromium (headless, driven by
Playwright) against a real `legibility serve` on loopback, one server per test
module; screenshots of every screen and axe-core on every page."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from server.db import Database
from server.models import Response
from tests.factories import ADMIN, ADMIN_TOKEN, ROOT
from tests.servers import Server, free_port

playwright = pytest.importorskip("playwright.sync_api")
CHROMIUM = "/usr/bin/chromium"
SHOTS = ROOT / "test-output" / "screenshots"
#: Where the docs' pictures live; `LEGIBILITY_DOCS_SCREENSHOTS=1 pytest ...` makes the browser
#: tests write them there too (a plain test run leaves docs/img as it is).
DOCS_IMG = ROOT / "docs" / "img"
DOCS_SHOTS = bool(os.environ.get("LEGIBILITY_DOCS_SCREENSHOTS"))
TARGET = [2, 7]
DESKTOP = {"width": 1280, "height": 800}
PHONE = {
    "viewport": {"width": 390, "height": 844},
    "device_scale_factor": 2,
    "is_mobile": True,
    "has_touch": True,
}

#: Every browser test module carries this mark (in CI a missing chromium fails instead).
needs_chromium = pytest.mark.skipif(
    not Path(CHROMIUM).exists() and not os.environ.get("CI"),
    reason="Debian's chromium is not installed, so the browser tests did not run",
)

#: Refusals the tests provoke on purpose (a wrong token, an invalid config, going offline)
#: are logged by chromium as console errors; anything else on the console fails the test.
EXPECTED_CONSOLE = ("Failed to fetch", "ERR_INTERNET_DISCONNECTED", "status of 401", "status of 422")


def study_config(slug: str, port: int, **overrides) -> dict:
    config = {
        "kind": "learning",
        "slug": slug,
        "environment": "env1",
        "episodes": 2,
        "conditions": [{"observer": "human", "runs": 3}],
        "human_feedback": {"judged_episodes": [0, 1]},
        "tasks_per_participant": 3,
        "ask_confidence": True,
        # heading for the alternative goal: a practice round never shows where the learning target is
        "practice": [{"path": [[8, 4], [8, 3], [8, 2], [7, 2], [6, 2], [6, 1]], "goal": 1}],
        "questionnaire": [{"id": "strategy", "text": "How did you decide?", "kind": "text"}],
        "completion_url": f"http://127.0.0.1:{port}/api/v1/health?cc={{code}}",
    }
    config.update(overrides)
    return config


def start_server(tmp_path_factory, name: str):
    folder = tmp_path_factory.mktemp(name)
    srv = Server(f"sqlite:///{folder / 'browser.sqlite'}", free_port())
    srv.start()
    return srv


def launch(p):
    return p.chromium.launch(
        executable_path=CHROMIUM,
        headless=True,
        args=[
            "--no-sandbox",
            "--disable-background-networking",
            "--disable-gpu",
            "--disable-component-update",
        ],
    )


class PageErrors:
    """Collects uncaught page errors and unexpected console errors of a page."""

    def __init__(self, *, also_expected: tuple[str, ...] = ()) -> None:
        self.errors: list[str] = []
        self.expected = EXPECTED_CONSOLE + also_expected

    def watch(self, page) -> None:
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        page.on("console", lambda msg: self.errors.append(msg.text)
                if msg.type == "error" and not any(e in msg.text for e in self.expected) else None)  # fmt: skip


def new_page(browser, errors: PageErrors, **context_options):
    options = {"viewport": DESKTOP, "accept_downloads": True, **context_options}
    context = browser.new_context(**options)
    page = context.new_page()
    errors.watch(page)
    return page


def wait_until(page, expression: str, timeout: float = 30.0) -> None:
    """Poll a JavaScript expression. (Playwright's wait_for_function evaluates strings
    inside the page, which the page's Content-Security-Policy rightly forbids.)"""
    deadline = time.monotonic() + timeout
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {expression}")
        time.sleep(0.05)


_AXE = None


def axe_violations(page) -> list[str]:
    """axe-core's serious and critical violations on the page as it is now."""
    global _AXE
    if _AXE is None:
        from axe_playwright_python.sync_playwright import Axe  # ships axe.min.js: nothing is downloaded

        _AXE = Axe()
    results = _AXE.run(page).response
    return [
        f"{v['id']} ({v['impact']}): {v['help']} at {[n['target'] for n in v['nodes']][:3]}"
        for v in results["violations"]
        if v["impact"] in ("serious", "critical")
    ]


def shot(page, name: str, *, axe: bool = True, full_page: bool = True) -> None:
    """A screenshot for a person to look at, and axe-core on the same screen."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=full_page)
    if axe:
        violations = axe_violations(page)
        assert not violations, f"{name}: accessibility violations: {violations}"


def create(server: Server, config: dict) -> dict:
    response = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert response.status_code == 201, response.text
    return response.json()


def stored_responses(server: Server) -> list[Response]:
    db = Database(server.url)
    with db.transaction() as session:
        rows = list(session.scalars(select(Response).order_by(Response.id)))
        session.expunge_all()
    db.dispose()
    return rows


def visible_section(page) -> str:
    return page.locator("main > section:not([hidden])").first.get_attribute("id")


def storage(page, slug: str, pid: str | None, name: str):
    """One value of a participation's localStorage (parsed JSON when it is JSON)."""
    key = f"legibility:v2:{slug}:{'pid=' + pid if pid else 'anonymous'}:{name}"
    return page.evaluate(
        f"(() => {{ const v = localStorage.getItem({key!r}); try {{ return JSON.parse(v); }} catch {{ return v; }} }})()"
    )


def goal_cells(page) -> list[list[float]]:
    goals = page.locator("#grid .goal")
    cells = []
    for i in range(goals.count()):
        circle = goals.nth(i).locator("circle")
        cells.append([float(circle.get_attribute("cy")) - 0.5, float(circle.get_attribute("cx")) - 0.5])
    return cells


def answer_task(
    page, *, right: bool = True, keyboard: bool = False, confidence: int | None = 5, before=None
) -> str:
    """Answer the task on screen; returns its kind. Waits for the animation to end."""
    page.wait_for_selector("#task:not([hidden])")
    kind = page.locator("#task-kind").inner_text()
    page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
    cells = goal_cells(page)
    target = next(i for i, c in enumerate(cells) if c == [float(TARGET[0]), float(TARGET[1])])
    choice = target if right else 1 - target
    if before:
        before()
    if keyboard:
        page.keyboard.press(str(choice + 1))
        if confidence is not None:
            page.wait_for_selector("#confidence:not([hidden])")
            page.keyboard.press(str(confidence))
    else:
        page.locator("#choices button").nth(choice).click()
        if confidence is not None:
            page.locator("#confidence-buttons button").nth(confidence - 1).click()
    return kind


def join_and_start(page, url: str) -> None:
    page.goto(url)
    page.get_by_role("button", name="I agree").click()
    page.get_by_role("button", name="Start").click()


# ---------------------------------------------------------------- the study builder page
def click_cell(page, row: int, col: int) -> None:
    """Click a cell of the builder's grid."""
    page.locator(f'#grid rect.cell-hit[data-row="{row}"][data-col="{col}"]').click()


def settled(page) -> None:
    """Wait until the server has checked the builder's config as it is now (validation, scores, frontier)."""
    page.wait_for_timeout(50)
    before = page.evaluate("document.body.dataset.checked || '0'")
    wait_until(page, f"(document.body.dataset.checked || '0') !== {before!r}", timeout=15)


def admin_get(server: Any, path: str, **params: Any) -> httpx.Response:
    """GET an admin route of ``server`` (``/studies/...``) with the admin token; asserts 200."""
    answer = httpx.get(f"{server.base}/api/v1/admin{path}", headers=ADMIN, params=params, timeout=30)
    assert answer.status_code == 200, answer.text
    return answer


def sign_in_to_dashboard(page, server: Any) -> None:
    """Open the dashboard and sign in with the admin token; it lists the studies."""
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")


def sign_in_to_builder(page, server: Any) -> None:
    """Open the builder and sign in with the admin token; it shows its default grid."""
    page.goto(f"{server.base}/admin/builder")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#grid-section:not([hidden])")
    wait_until(page, "document.querySelectorAll('#grid .cell-hit').length > 0")


def empty_grid(page, rows: int, cols: int) -> None:
    """Size the builder's grid by typing (each field applied as it loses focus) and clear it."""
    for name, value in (("Rows", rows), ("Columns", cols)):
        page.get_by_label(name).fill(str(value))
        page.get_by_label(name).press("Tab")
    page.get_by_role("button", name="Clear the grid").click()


def builder_config(page) -> dict:
    """The builder's config as its JSON box shows it."""
    return json.loads(page.locator("#config-json").input_value())


def builder_messages(page, which: str = "config-errors") -> list[str]:
    return page.locator(f"#{which} li").all_inner_texts()


def refusal_messages(server: Any, config: dict) -> list[str]:
    """What ``POST /admin/studies`` answers for an invalid config, one line a field (as the builder lists them)."""
    answer = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert answer.status_code == 422, answer.text
    return [f"{e['field']}: {e['message']}" if e["field"] != "body" else e["message"] for e in answer.json()["errors"]]


#: The page position of a plane's point [x, y] in the builder's drawing, scrolled into view: the
#: plane's rectangle spans its width and height (y up), mapped to the screen by the SVG's own transform.
_PLANE_POINT = """([x, y, width, height]) => {
  const svg = document.getElementById('grid');
  const edge = svg.querySelector('rect.plane-edge');
  const scale = Number(edge.getAttribute('width')) / width;
  const place = () => new DOMPoint(x * scale, (height - y) * scale).matrixTransform(svg.getScreenCTM());
  let at = place();
  if (at.y < 0 || at.y > innerHeight) { window.scrollBy(0, at.y - innerHeight / 2); at = place(); }
  return [at.x, at.y];
}"""


def click_point(page, x: float, y: float) -> None:
    """Click the point [x, y] of the builder's plane (a real mouse click at its place on the page)."""
    env = builder_config(page)["environment"]
    px, py = page.evaluate(_PLANE_POINT, [x, y, env["width"], env["height"]])
    page.mouse.click(px, py)


#: The plane the browser tests show: a square obstacle between the start and two goals.
SQUARE_PLANE = {"kind": "plane", "name": "square", "width": 10, "height": 10, "start": [5, 0.5],
                "goals": [[3, 8], [7, 8]], "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}  # fmt: skip
_FRAMES = """(n) => new Promise((resolve) => {
  const seen = [];
  const frame = (stamp) => {
    const m = /translate\\(([-\\d.e]+) ([-\\d.e]+)\\)/.exec(document.querySelector('#grid .agent').getAttribute('transform'));
    seen.push([stamp, Number(m[1]), Number(m[2])]);
    if (seen.length < n) requestAnimationFrame(frame); else resolve(seen);
  };
  requestAnimationFrame(frame);
})"""


def agent_frames(page, n: int = 12) -> list[tuple[float, float, float]]:
    """Where plane.js draws the agent on each of the next ``n`` animation frames: (the frame's
    time in ms, x, y in page units)."""
    return [tuple(frame) for frame in page.evaluate(_FRAMES, n)]
