"""The participant page and the dashboard in a real browser (Debian's chromium,
headless, driven by Playwright) against a real `legibility serve` on loopback."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import time
import zipfile

import httpx
import pytest

from tests.browser_support import (
    PHONE,
    answer_task,
    create,
    goal_cells,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    start_server,
    storage,
    stored_responses,
    study_config,
    wait_until,
)
from tests.factories import ADMIN, ADMIN_TOKEN, ROOT

pytestmark = needs_chromium


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "browser")
    yield srv
    srv.stop()




@pytest.fixture
def page(browser, errors):
    page = new_page(browser, errors)
    yield page
    page.context.close()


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

    # the practice round heads for the other goal: naming the learning target is wrong here
    assert "Practice" in answer_task(page, right=True, keyboard=True)
    wait_until(page, "document.getElementById('feedback').textContent.length > 0")
    assert "Not quite" in page.locator("#feedback").inner_text()
    shot(page, "03-practice-feedback")

    answer_task(page)
    wait_until(page, "JSON.parse(localStorage.getItem('legibility:v2:web:pid=web-1:outbox') || '[]').length === 0")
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
    join_and_start(page, f"{server.base}/s/offline?PROLIFIC_PID=offline-1")
    answer_task(page)
    page.wait_for_selector("#task:not([hidden])")
    page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
    page.context.set_offline(True)
    answer_task(page)  # cannot reach the server: it waits in the outbox
    wait_until(page, "document.getElementById('status').textContent.includes('Connection lost')")
    pending = storage(page, "offline", "offline-1", "outbox")
    assert len(pending) == 1
    shot(page, "07-offline")
    assert len(stored_responses(server)) == len(before) + 1
    page.context.set_offline(False)
    page.reload()  # the page starts by resending the outbox, with the same response_id
    answer_task(page)
    page.wait_for_selector("#done:not([hidden])")
    assert storage(page, "offline", "offline-1", "outbox") == []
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
    shot(page, "09-admin-login")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    shot(page, "10-admin-studies")

    bad = study_config("dash", server.port, conditions=[{"observer": "robot", "runs": 1}])
    page.locator("#config").fill(json.dumps(bad))
    page.get_by_role("button", name="Create and start at once").click()
    page.wait_for_selector("#config-errors li")
    assert "conditions[0].observer" in page.locator("#config-errors").inner_text()
    shot(page, "11-admin-validation")
    good = study_config("dash", server.port, practice=[], questionnaire=[], tasks_per_participant=30,
                        conditions=[{"observer": "human", "runs": 2}, {"observer": "Q-OBS-P", "runs": 2}])  # fmt: skip
    page.locator("#config").fill(json.dumps(good))
    page.get_by_role("button", name="Create and start at once").click()
    page.wait_for_selector("text=Created dash")
    page.get_by_role("link", name="dash", exact=False).first.click()
    page.wait_for_selector("#study:not([hidden])")

    bots = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "bots", "--url", server.base, "--study", "dash", "--participants", "3",
         "--not-pilot"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    wait_until(page, "Number(document.getElementById('responses').textContent) > 5", timeout=60)
    bots.wait(timeout=120)
    wait_until(page, "document.querySelectorAll('#runs-body tr').length === 4")
    page.locator("#runs-body button").first.click()
    wait_until(page, "document.getElementById('run-caption').textContent.includes('greedy trajectory')")
    assert page.locator("#run-grid polyline").get_attribute("points")
    assert page.locator("#curves .series").count() == 2
    shot(page, "12-admin-progress")
    with page.expect_download() as info:
        page.get_by_role("button", name="Download export (zip)").click()
    path = tmp_path / "export.zip"
    info.value.save_as(path)
    archive = zipfile.ZipFile(io.BytesIO(path.read_bytes()))
    assert "responses.csv" in archive.namelist()
    assert archive.read("responses.csv").decode().count("\n") > 5


def test_stop_when_you_know_double_clicks_and_a_phone_screen(server, browser, errors):
    path = [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]]
    create(server, {"kind": "judgement", "slug": "stop-web", "mode": "stop", "trajectories": [{"path": path}], "ask_confidence": True,
                    "tasks_per_participant": 1})  # fmt: skip
    page = new_page(browser, errors, **PHONE)
    context = page.context
    before = {r.response_id for r in stored_responses(server)}
    join_and_start(page, f"{server.base}/s/stop-web?PROLIFIC_PID=phone-1")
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


def test_a_click_on_the_agent_standing_on_a_goal_answers_that_goal(server, page):
    """A trajectory shown whole ends on a goal: the agent is drawn over that goal's disc, and a
    click at the disc's centre (on the agent) is the goal's, as it looks."""
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]
    config = {"kind": "judgement", "slug": "on-goal", "environment": "env1", "mode": "prefix",
              "prefix_fractions": [1.0], "trajectories": [{"path": path}], "tasks_per_participant": 1}  # fmt: skip
    create(server, config)
    before = {r.response_id for r in stored_responses(server)}
    join_and_start(page, f"{server.base}/s/on-goal?PROLIFIC_PID=on-goal-1&STUDY_ID=s&SESSION_ID=x")
    page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
    target = page.locator("#grid .goal").nth(next(i for i, c in enumerate(goal_cells(page)) if c == [2.0, 7.0]))
    disc = target.locator("circle").bounding_box()
    agent = page.locator("#grid .agent").bounding_box()
    centre = (disc["x"] + disc["width"] / 2, disc["y"] + disc["height"] / 2)
    assert agent["x"] < centre[0] < agent["x"] + agent["width"] and agent["y"] < centre[1] < agent["y"] + agent["height"]
    page.mouse.click(*centre)
    page.wait_for_selector("#done:not([hidden]), #questionnaire:not([hidden])", timeout=15_000)
    answered = [r for r in stored_responses(server) if r.response_id not in before]
    assert [(r.kind, r.goal, r.correct) for r in answered] == [("judgement", 0, True)]


def test_a_paused_study_says_so_before_consent(server, page):
    # (a draft's plain link: test_browser_researcher's preview test)
    create(server, {"kind": "judgement", "environment": "env1", "slug": "resting", "tasks_per_participant": 1,
                    "trajectories": [{"path": [[8, 4], [7, 4], [6, 4]]}]})  # fmt: skip
    assert httpx.post(f"{server.base}/api/v1/admin/studies/resting/pause", headers=ADMIN, timeout=30).status_code == 200
    page.goto(f"{server.base}/s/resting?PROLIFIC_PID=resting-1&STUDY_ID=s&SESSION_ID=x")
    page.wait_for_selector("#not-open:not([hidden])")
    assert page.locator("#not-open-text").inner_text().startswith("This study is paused")
    assert page.locator("#consent").is_hidden()
