"""What a new researcher's walkthrough (issue 24's last check) found, each fixed the way it was met,
in real chromium: the builder sets the attention checks and the screen-out (code, end at once)
without JSON and shows what creating the study would warn about while drawing; a practice
round's answer follows the goal its path ends at; a smaller grid keeps the start on it; a
participant who fails the check is screened out with the builder's code; the dashboard creates
a draft (Preview, Launch) and shows the creation warnings."""

from __future__ import annotations

import csv
import io
import json

import pytest

from tests.browser_support import (
    admin_get,
    click_cell,
    goal_cells,
    join_and_start,
    needs_chromium,
    new_page,
    settled,
    shot,
    start_server,
    wait_until,
)
from tests.factories import ADMIN_TOKEN

pytestmark = needs_chromium
SLUG = "screened"
TARGET = [0, 4]
#: Two trajectories from the start [4, 2] of a 5x5 grid to the target at the top right.
TRAJECTORIES = [
    [[3, 2], [2, 2], [1, 2], [1, 3], [0, 3], [0, 4]],
    [[4, 3], [4, 4], [3, 4], [2, 4], [1, 4], [0, 4]],
]
#: A practice round to goal 3 (at [2, 0]) and an attention check to goal 2 (at [0, 0]).
PRACTICE = [[4, 1], [4, 0], [3, 0], [2, 0]]
CHECK = [[4, 1], [3, 1], [2, 1], [1, 1], [1, 0], [0, 0]]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "walkthrough")
    yield srv
    srv.stop()



def sign_in(page, server, path: str) -> None:
    page.goto(f"{server.base}{path}")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()


def warnings(page, ul: str = "config-warnings") -> str:
    return " | ".join(page.locator(f"#{ul} li").all_inner_texts())


def draw(page, *, tool: str, cells) -> None:
    page.get_by_label(tool).check()
    for row, col in cells:
        click_cell(page, row, col)


def build_the_study(page, server) -> None:
    """Draw the grid and the paths, then set the study up in the form only."""
    sign_in(page, server, "/admin/builder")
    wait_until(page, "document.querySelectorAll('#grid .cell-hit').length > 0")
    # a smaller grid: the template's start [6, 3] would be off it, so it moves onto it
    page.get_by_label("Rows").fill("5")
    page.get_by_label("Rows").press("Tab")
    assert "The start was off the grid: it is [4, 3] now." in page.locator("#cell-status").inner_text()
    assert json.loads(page.locator("#config-json").input_value())["environment"]["start"] == [4, 3]
    page.get_by_label("Columns").fill("5")
    page.get_by_label("Columns").press("Tab")
    page.get_by_role("button", name="Clear the grid").click()
    draw(page, tool="adds or removes a goal", cells=[TARGET, [0, 0], [2, 0]])
    assert "No path yet: add a trajectory, then click the cells from S" in page.locator("#items").inner_text()
    for items, button in ((TRAJECTORIES, "Add a trajectory"), ([PRACTICE], "Add a practice round"),
                          ([CHECK], "Add an attention check")):  # fmt: skip
        for path in items:
            page.get_by_role("button", name=button).click()
            for row, col in path:
                click_cell(page, row, col)
    # the practice round ends at goal 3: its answer follows (it was the first goal that is not the target)
    answer = page.get_by_label("The right answer of practice round 1")
    assert answer.input_value() == "2"
    practice = page.locator('#items .path-item[data-list="practice"] .legibility')
    assert practice.inner_text() == "ends at goal 3, its answer"
    answer.select_option("1")
    wait_until(page, "document.querySelector('#items .path-item[data-list=\"practice\"] .legibility')"
                     ".textContent === 'ends at goal 3, but its answer is goal 2'")  # fmt: skip
    page.get_by_label("The right answer of practice round 1").select_option("2")
    page.get_by_label("Slug").fill(SLUG)
    page.get_by_role("button", name="Fill the texts from the template").click()
    settled(page)
    # what creating the study would say, while drawing: 2 tasks (not 10), the check never shown
    shown = warnings(page)
    assert "tasks_per_participant: each participant will get 2 tasks, not 10" in shown, shown
    assert "attention_checks: each participant will see no attention check" in shown, shown
    assert "[your name], [your institution], [contact e-mail], [N] are still to be filled in" in shown, shown
    page.get_by_label("Tasks per participant").fill("2")
    page.get_by_label("One check after every").fill("1")
    settled(page)
    assert "attention_checks.max_failures: 2, but each participant sees only 1 attention check" in warnings(page)
    page.get_by_label("Failed checks that exclude").fill("1")
    page.get_by_label("An excluded participant stops at once (screened out)").check()
    page.locator("#screen-out-code").fill("SCREENED1")
    page.locator("#completion-code").fill("DONE1")
    # a completion URL on this server, so the redirect stays here
    page.locator("#completion-url").fill(f"{server.base}/api/v1/health?cc={{code}}")
    settled(page)
    assert "attention_checks" not in warnings(page) and "tasks_per" not in warnings(page)
    assert page.locator("#config-errors li").count() == 0
    page.locator("#checks").scroll_into_view_if_needed()
    shot(page, "70-walkthrough-checks")


def fail_every_check(page) -> None:
    """Answer the target each time: right on the tasks, wrong on the check (whose answer is goal 2)."""
    for _ in range(10):
        page.wait_for_selector("#task:not([hidden]), #done:not([hidden])")
        if page.locator("#done").is_visible():
            return
        page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
        progress = page.locator("#progress-text").inner_text()
        page.locator("#choices button").nth(goal_cells(page).index([float(TARGET[0]), float(TARGET[1])])).click()
        wait_until(page, f"document.querySelector('#progress-text').textContent !== {progress!r}"
                         " || !document.getElementById('done').hidden")  # fmt: skip
    raise AssertionError("the study did not end")


def test_a_study_with_a_screen_out_is_built_launched_and_screens_out_without_json(server, browser, errors):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    build_the_study(page, server)
    page.get_by_role("button", name="Save as a draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    stored = admin_get(server, f"/studies/{SLUG}/config").json()
    assert stored["attention_checks"] == {
        "items": [{"path": [[4, 2], *CHECK], "goal": 1}], "every": 1, "max_failures": 1, "end_on_exclusion": True}
    assert stored["practice"] == [{"path": [[4, 2], *PRACTICE], "goal": 2}]
    assert (stored["screen_out_code"], stored["completion_code"], stored["tasks_per_participant"]) == (
        "SCREENED1", "DONE1", 2)
    # the draft being edited again is no "slug taken" warning: saving replaces it
    page.get_by_label("Title").fill("Where is the robot going? (v2)")
    settled(page)
    assert "slug" not in warnings(page) and page.locator("#config-errors li").count() == 0
    page.get_by_role("button", name="Save the draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    page.get_by_role("button", name="Launch").click()
    wait_until(page, "document.getElementById('saved').textContent.includes('active')")

    participant = new_page(browser, errors)
    join_and_start(participant, f"{server.base}/s/{SLUG}?PROLIFIC_PID=fails-the-check&STUDY_ID=s&SESSION_ID=x")
    fail_every_check(participant)
    done = participant.locator("#done").inner_text()
    assert "The study has ended for you" in done and "SCREENED1" in done, done
    assert "cc=SCREENED1" in participant.get_by_role("link", name="go back now").get_attribute("href")
    shot(participant, "71-walkthrough-screened-out")
    paid = list(csv.DictReader(io.StringIO(admin_get(server, f"/studies/{SLUG}/payments").text)))
    assert [(p["external_id"], p["outcome"]) for p in paid] == [("fails-the-check", "screened_out")]
    page.context.close()
    participant.context.close()


def test_the_dashboard_creates_a_draft_to_preview_and_launch_and_shows_the_warnings(server, browser, errors):
    page = new_page(browser, errors)
    sign_in(page, server, "/admin")
    page.wait_for_selector("#studies:not([hidden])")
    config = {"kind": "judgement", "slug": "pasted", "environment": "env1", "tasks_per_participant": 4,
              "trajectories": [{"path": [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]}]}  # fmt: skip
    page.locator("#config").fill(json.dumps(config))
    page.get_by_role("button", name="Create as a draft").click()
    wait_until(page, "document.getElementById('config-ok').textContent.includes('as a draft')")
    assert "each participant will get 1 tasks, not 4" in warnings(page)
    assert admin_get(server, "/studies/pasted").json()["status"] == "draft"
    page.locator("#studies-body a", has_text="pasted").click()
    wait_until(page, "!document.getElementById('launch').hidden")
    assert page.locator("#preview").is_visible() and page.locator("#pause").is_hidden()
    # a preview's answer: marked a pilot's in the recent answers, counted apart in the judgement panel
    page.get_by_role("button", name="Preview").click()
    with page.context.expect_page() as opened:
        page.get_by_role("link", name="Open the preview").click()
    pilot = opened.value
    errors.watch(pilot)
    pilot.get_by_role("button", name="I agree").click()
    pilot.get_by_role("button", name="Start").click()
    pilot.locator("#choices button:not([disabled])").first.click(timeout=30_000)
    wait_until(page, "document.getElementById('recent-body').textContent.includes('(pilot)')", timeout=15)
    wait_until(page, "document.getElementById('pilots').textContent === '1'", timeout=15)
    assert page.locator("#pilots-line").is_visible()
    wait_until(page, "document.getElementById('participants').textContent.includes('of whom pilots')")
    assert page.locator("#quota-label").inner_text().startswith("Participants: 0 of")
    pilot.close()
    page.get_by_role("button", name="Launch").click()
    wait_until(page, "!document.getElementById('pause').hidden")
    assert admin_get(server, "/studies/pasted").json()["status"] == "active"
    page.context.close()
