"""The participant page and the dashboard in a real browser (Debian's chromium,
headless, driven by Playwright) against a real `legibility serve` on loopback."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select

from server.db import Database
from server.models import Response
from tests.conftest import ADMIN, ADMIN_TOKEN, ROOT
from tests.servers import Server, free_port

playwright = pytest.importorskip("playwright.sync_api")
CHROMIUM = "/usr/bin/chromium"
SHOTS = ROOT / "test-output" / "screenshots"
TARGET = [2, 7]

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists() and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (.ci/run installs it)",
)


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
        # practice never names the target (the server refuses it: the answer would give tasks away)
        "practice": [{"path": [[8, 4], [8, 3], [8, 2], [7, 2], [6, 2], [6, 1]], "goal": 1}],
        "questionnaire": [{"id": "strategy", "text": "How did you decide?", "kind": "text"}],
        "completion_url": f"http://127.0.0.1:{port}/api/v1/health?cc={{code}}",
    }
    config.update(overrides)
    return config


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("browser")
    srv = Server(f"sqlite:///{folder / 'browser.sqlite'}", free_port())
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-background-networking",
                "--disable-gpu",
                "--disable-component-update",
            ],
        )
        yield browser
        browser.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1100, "height": 900}, accept_downloads=True)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    # Refusals the tests provoke on purpose (a wrong token, an invalid config, going offline) are expected.
    expected = ("Failed to fetch", "ERR_INTERNET_DISCONNECTED", "status of 401", "status of 422")
    page.on("console", lambda msg: errors.append(msg.text)
            if msg.type == "error" and not any(e in msg.text for e in expected) else None)  # fmt: skip
    yield page
    context.close()
    assert not errors, f"the page reported errors: {errors}"


def wait_until(page, expression: str, timeout: float = 30.0) -> None:
    """Poll a JavaScript expression. (Playwright's wait_for_function evaluates strings
    inside the page, which the page's Content-Security-Policy rightly forbids.)"""
    deadline = time.monotonic() + timeout
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {expression}")
        time.sleep(0.05)


def shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def create(server: Server, config: dict) -> dict:
    response = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert response.status_code == 201, response.text
    return response.json()


def visible_section(page) -> str:
    return page.locator("main > section:not([hidden])").first.get_attribute("id")


def answer_task(page, *, right: bool = True, keyboard: bool = False, confidence: int = 5) -> str:
    """Answer the task on screen; returns its kind. Waits for the animation to end."""
    page.wait_for_selector("#task:not([hidden])")
    kind = page.locator("#task-kind").inner_text()
    page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
    goals = page.locator("#grid .goal")
    cells = []
    for i in range(goals.count()):
        circle = goals.nth(i).locator("circle")
        cells.append([float(circle.get_attribute("cy")) - 0.5, float(circle.get_attribute("cx")) - 0.5])
    target = next(i for i, c in enumerate(cells) if c == [float(TARGET[0]), float(TARGET[1])])
    choice = target if right else 1 - target
    if keyboard:
        page.keyboard.press(str(choice + 1))
        page.wait_for_selector("#confidence:not([hidden])")
        page.keyboard.press(str(confidence))
    else:
        page.locator("#choices button").nth(choice).click()
        page.locator("#confidence-buttons button").nth(confidence - 1).click()
    return kind


def stored_responses(server: Server) -> list[Response]:
    db = Database(server.url)
    with db.transaction() as session:
        rows = session.scalars(select(Response).order_by(Response.id)).all()
    db.dispose()
    return rows


def test_participant_from_link_to_completion_with_a_reload(server, page):
    created = create(server, study_config("web", server.port))
    before = {r.response_id for r in stored_responses(server)}
    page.goto(f"{server.base}/s/web?PROLIFIC_PID=web-1&STUDY_ID=s&SESSION_ID=x")
    page.wait_for_selector("#consent:not([hidden])")
    assert "agree" in page.locator("#consent-text").inner_text()
    shot(page, "01-consent")
    page.get_by_role("button", name="I agree").click()
    page.wait_for_selector("#instructions:not([hidden])")
    shot(page, "02-instructions")
    page.get_by_role("button", name="Start").click()

    assert "Practice" in answer_task(page, right=True, keyboard=True)  # the target: wrong for this practice
    wait_until(page, "document.getElementById('feedback').textContent.length > 0")
    assert "Not quite" in page.locator("#feedback").inner_text()
    shot(page, "03-practice-feedback")

    answer_task(page)
    wait_until(page, "JSON.parse(localStorage.getItem('legibility:web:outbox') || '[]').length === 0")
    shot(page, "04-task")
    page.reload()  # resumes where it was: no consent again
    page.wait_for_selector("#task:not([hidden]), #wait:not([hidden])")
    assert page.locator("#consent").is_hidden()
    answer_task(page, keyboard=True)
    answer_task(page)

    page.wait_for_selector("#questionnaire:not([hidden])")
    shot(page, "05-questionnaire")
    page.get_by_label("How did you decide?").fill("It turned right early.")
    page.get_by_role("button", name="Send").click()
    page.wait_for_selector("#done:not([hidden])")
    shot(page, "06-done")
    assert page.locator("#completion-code").inner_text() == created["completion_code"]
    assert page.locator("#receipt").inner_text()
    page.wait_for_url(f"**/api/v1/health?cc={created['completion_code']}", timeout=15_000)

    responses = [r for r in stored_responses(server) if r.response_id not in before]
    assert [r.kind for r in responses] == ["practice", "learning", "learning", "learning"]
    assert [r.counted for r in responses] == [False, True, True, True]
    assert all(r.confidence == 5 and r.response_time_ms is not None for r in responses)


def test_answers_survive_a_dropped_network_and_a_reload(server, page):
    created = create(
        server, study_config("offline", server.port, practice=[], questionnaire=[], tasks_per_participant=3)
    )
    before = {r.response_id for r in stored_responses(server)}
    page.goto(f"{server.base}/s/offline?PROLIFIC_PID=offline-1")
    page.get_by_role("button", name="I agree").click()
    page.get_by_role("button", name="Start").click()
    answer_task(page)
    page.wait_for_selector("#task:not([hidden])")
    page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
    page.context.set_offline(True)
    answer_task(page)  # cannot reach the server: it waits in the outbox
    wait_until(page, "document.getElementById('status').textContent.includes('Connection lost')")
    pending = page.evaluate("JSON.parse(localStorage.getItem('legibility:offline:outbox'))")
    assert len(pending) == 1
    shot(page, "07-offline")
    assert len(stored_responses(server)) == len(before) + 1
    page.context.set_offline(False)
    page.reload()  # the page starts by resending the outbox, with the same response_id
    answer_task(page)
    page.wait_for_selector("#done:not([hidden])")
    assert page.evaluate("localStorage.getItem('legibility:offline:outbox')") == "[]"
    assert page.locator("#completion-code").inner_text() == created["completion_code"]
    ids = [r.response_id for r in stored_responses(server) if r.response_id not in before]
    assert len(ids) == 3 and len(set(ids)) == 3  # every answer once: none lost, none doubled
    assert pending[0]["response_id"] in ids


def _interactive(page) -> list[dict]:
    return page.evaluate(
        """() => [...document.querySelectorAll('button, a[href], input, select, textarea, [tabindex="0"]')]
              .filter((el) => el.offsetParent !== null || el.getBoundingClientRect().width > 0)
              .filter((el) => !el.disabled && !el.closest('[hidden]'))
              .map((el) => ({ tag: el.tagName, id: el.id, name: (el.getAttribute('aria-label') ||
                   (el.labels && el.labels[0] && el.labels[0].textContent) || el.textContent || '').trim() }))"""
    )


def _tab_reaches(page, count: int) -> set[str]:
    reached = set()
    for _ in range(count + 3):
        page.keyboard.press("Tab")
        reached.add(page.evaluate("""() => { const e = document.activeElement; return e.tagName + '|' + (e.id ||
            e.getAttribute('aria-label') || e.textContent.trim()).slice(0, 40); }"""))  # fmt: skip
    return reached


def test_every_control_is_labelled_and_keyboard_reachable(server, page):
    create(server, study_config("a11y", server.port, practice=[], questionnaire=[]))
    page.goto(f"{server.base}/s/a11y?PROLIFIC_PID=a11y-1")
    page.wait_for_selector("#consent:not([hidden])")
    for check_page in ("consent", "task"):
        if check_page == "task":
            page.get_by_role("button", name="I agree").click()
            page.get_by_role("button", name="Start").click()
            page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
        controls = _interactive(page)
        assert controls and all(c["name"] for c in controls), controls
        reached = _tab_reaches(page, len(controls))
        for c in controls:
            key = f"{c['tag']}|{(c['id'] or c['name'])[:40]}"
            assert key in reached, f"{key} is not reachable with Tab on the {check_page} page"
    tree = page.locator("main").aria_snapshot()
    for name in ("Goal 1", "Goal 2", "Replay"):
        assert name in tree
    assert 'progressbar "Progress"' in tree


def test_experimenter_creates_a_study_watches_progress_and_downloads_the_export(server, page, tmp_path):
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill("wrong")
    page.get_by_role("button", name="Sign in").click()
    wait_until(page, "document.getElementById('login-error').textContent.length > 0")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    shot(page, "10-admin-studies")

    bad = study_config("dash", server.port, conditions=[{"observer": "robot", "runs": 1}])
    page.locator("#config").fill(json.dumps(bad))
    page.get_by_role("button", name="Create").click()
    page.wait_for_selector("#config-errors li")
    assert "conditions[0].observer" in page.locator("#config-errors").inner_text()
    shot(page, "11-admin-validation")
    good = study_config("dash", server.port, practice=[], questionnaire=[], tasks_per_participant=30,
                        conditions=[{"observer": "human", "runs": 2}, {"observer": "Q-OBS-P", "runs": 2}])  # fmt: skip
    page.locator("#config").fill(json.dumps(good))
    page.get_by_role("button", name="Create").click()
    page.wait_for_selector("text=Created dash")
    page.get_by_role("link", name="dash", exact=False).first.click()
    page.wait_for_selector("#study:not([hidden])")

    bots = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "bots", "--url", server.base, "--study", "dash", "--participants", "3"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    wait_until(page, "Number(document.getElementById('responses').textContent) > 5", timeout=60)
    bots.wait(timeout=120)
    wait_until(page, "document.querySelectorAll('#runs-body tr').length === 4")
    page.locator("#runs-body button").first.click()
    wait_until(page, "document.getElementById('run-caption').textContent.includes('greedy trajectory')")
    assert page.locator("#run-grid polyline").get_attribute("points")
    assert page.locator("#curves polyline").count() == 2
    shot(page, "12-admin-progress")
    with page.expect_download() as info:
        page.get_by_role("button", name="Download export (zip)").click()
    path = tmp_path / "export.zip"
    info.value.save_as(path)
    archive = zipfile.ZipFile(io.BytesIO(path.read_bytes()))
    assert "responses.csv" in archive.namelist()
    assert archive.read("responses.csv").decode().count("\n") > 5


def test_stop_when_you_know_double_clicks_and_a_phone_screen(server, browser):
    path = [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]]
    create(server, {"kind": "judgement", "slug": "stop-web", "mode": "stop", "trajectories": [{"path": path}], "ask_confidence": True,
                    "tasks_per_participant": 1})  # fmt: skip
    context = browser.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True,
                                  has_touch=True)  # fmt: skip
    page = context.new_page()
    before = {r.response_id for r in stored_responses(server)}
    page.goto(f"{server.base}/s/stop-web?PROLIFIC_PID=phone-1")
    page.get_by_role("button", name="I agree").click()
    page.get_by_role("button", name="Start").click()
    page.wait_for_selector("#task:not([hidden])")
    assert page.locator("#stop").is_visible() and page.locator("#replay").is_hidden()
    time.sleep(0.8)  # let a few steps play, then stop with the space bar
    page.keyboard.press(" ")
    page.wait_for_selector("#choices button:not([disabled])")
    shown = page.evaluate("document.querySelector('#grid .trail').getAttribute('points').split(' ').length")
    assert 2 <= shown < len(path)
    no_overflow = page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    assert no_overflow, "the page must not scroll sideways on a phone"
    shot(page, "08-phone-stop")
    page.locator("#choices button").first.dblclick()  # a double click answers once
    page.locator("#confidence-buttons button").nth(3).dblclick()
    page.wait_for_selector("#done:not([hidden])")
    new = [r for r in stored_responses(server) if r.response_id not in before]
    assert len(new) == 1
    assert new[0].stop_step == shown - 1 and new[0].stop_time_ms > 0
    context.close()
