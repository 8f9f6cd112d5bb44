"""Issue "The researcher's side", the participant page's items in real chromium: a link without the
Prolific ID is told before consent; a preview link opens a draft; the progress bar counts attention
checks the same way at a check and on the done page; a screened-out participant's done page shows
the screen-out code. Every new screen screenshotted and checked with axe-core."""

from __future__ import annotations

import re
from urllib.parse import urlsplit

import httpx
import pytest

from tests.browser_support import (
    answer_task,
    create,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    sign_in_to_dashboard,
    start_server,
    visible_section,
    wait_until,
)
from tests.factories import ADMIN

pytestmark = needs_chromium

PATHS = [
    [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]],
    [[8, 4], [8, 5], [8, 6], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
    [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
    [[8, 4], [7, 4], [6, 4], [6, 5], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
]
#: An attention check heading for env1's target (goal 0): answering the target passes it.
PASSABLE = {"path": [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5]], "goal": 0}
#: One heading for goal 1: answering the target fails it.
FAILED_BY_TARGET = {"path": [[8, 4], [8, 3], [8, 2], [7, 2], [6, 2], [6, 1]], "goal": 1}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "researcher")
    yield srv
    srv.stop()


#: The refusals these tests provoke on purpose (chromium logs them as console errors).
ALSO_EXPECTED = ("status of 409",)


def judgement(slug: str, **overrides) -> dict:
    config = {
        "kind": "judgement", "slug": slug, "environment": "env1", "prefix_fractions": [0.5],
        "trajectories": [{"path": p} for p in PATHS], "animation_step_ms": 30,
    }  # fmt: skip
    config.update(overrides)
    return config


def progress_text(page) -> str:
    return page.locator("#progress-text").inner_text()


def test_a_link_without_the_prolific_id_is_told_before_consent(server, browser, errors):
    create(server, judgement("needs-id", completion_url="https://app.prolific.com/submissions/complete?cc={code}"))
    page = new_page(browser, errors)
    page.goto(f"{server.base}/s/needs-id")
    page.wait_for_selector("#missing-id:not([hidden])")
    text = page.locator("#missing-id").inner_text()
    assert "This link is missing your Prolific ID. Please open the study from Prolific" in text
    assert page.get_by_role("button", name="I agree").is_hidden()
    assert not page.locator("main button:visible").count()  # nothing to press: no consent, no join
    shot(page, "researcher-01-missing-prolific-id")
    page.goto(f"{server.base}/s/needs-id?PROLIFIC_PID=someone&STUDY_ID=s&SESSION_ID=x")
    page.wait_for_selector("#consent:not([hidden])")
    assert page.get_by_role("button", name="I agree").is_visible()


def test_a_preview_link_opens_a_draft_that_refuses_its_plain_link(server, browser, errors):
    response = httpx.post(f"{server.base}/api/v1/admin/studies?draft=true", json=judgement("draft-1"), headers=ADMIN)
    assert response.status_code == 201, response.text
    page = new_page(browser, errors)
    page.goto(f"{server.base}/s/draft-1?PROLIFIC_PID=early")
    page.wait_for_selector("#not-open:not([hidden])")  # said before consent: nobody agrees in vain
    assert "has not started" in page.locator("#not-open-text").inner_text()
    assert page.locator("#consent").is_hidden()
    link = httpx.post(f"{server.base}/api/v1/admin/studies/draft-1/preview", headers=ADMIN).json()["url"]
    preview = new_page(browser, errors)
    join_and_start(preview, f"{server.base}/s/draft-1?{urlsplit(link).query}")
    answer_task(preview, confidence=None)
    wait_until(preview, "document.querySelector('#progress-text').textContent.startsWith('1 of')")


def test_the_progress_bar_counts_attention_checks_alike_at_a_check_and_at_the_end(server, browser, errors):
    # 4 trajectories give 4 tasks (not 6); a check after every 2 of them: one check (none after the last task)
    create(server, judgement("progress", tasks_per_participant=6,
                             attention_checks={"items": [PASSABLE, PASSABLE], "every": 2}))  # fmt: skip
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/progress?PROLIFIC_PID=watcher")
    seen = []
    for _ in range(10):
        page.wait_for_selector("#task:not([hidden]), #done:not([hidden])")
        if visible_section(page) == "done":
            break
        wait_until(page, "/^\\d+ of \\d+ done$/.test(document.querySelector('#progress-text').textContent)")
        seen.append(progress_text(page))
        answer_task(page, confidence=None)
        wait_until(page, f"document.querySelector('#progress-text').textContent !== {seen[-1]!r}"
                         " || !document.querySelector('#done').hidden")  # fmt: skip
    page.wait_for_selector("#done:not([hidden])")
    wait_until(page, "document.querySelector('#progress-text').textContent === '5 of 5 done'")
    # every screen asked, the check among them, shows a total the end agrees with, never a full bar
    assert seen == [f"{i} of 5 done" for i in range(5)], seen
    assert page.locator(".progress").get_attribute("aria-valuenow") == "100"


def test_a_screened_out_participant_sees_the_screen_out_code(server, browser, errors):
    create(server, judgement(
        "screened", tasks_per_participant=4, screen_out_code="SCREENOUT1", completion_code="FINISHED1",
        attention_checks={"items": [FAILED_BY_TARGET], "every": 1, "max_failures": 1, "end_on_exclusion": True},
    ))  # fmt: skip
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/screened?PROLIFIC_PID=hasty")
    answer_task(page, confidence=None)  # a task
    answer_task(page, confidence=None)  # the check, failed: the end at once
    page.wait_for_selector("#done:not([hidden])")
    assert page.locator("#completion-code").inner_text() == "SCREENOUT1"
    assert page.locator("#screened-out-note").is_visible()
    assert re.fullmatch(r"2 of 2 done", progress_text(page))
    shot(page, "researcher-02-screened-out")
    other = new_page(browser, errors)
    join_and_start(other, f"{server.base}/s/screened?PROLIFIC_PID=careful")
    answer_task(other, confidence=None)
    other.wait_for_selector("#task:not([hidden])")
    # the check: name its own goal (the alternative, not the target)
    other.wait_for_selector("#choices button:not([disabled])")
    other.locator("#choices button").nth(_goal_position(other, [2, 1])).click()
    for _ in range(3):
        answer_task(other, confidence=None)
    other.wait_for_selector("#done:not([hidden])")
    assert other.locator("#completion-code").inner_text() == "FINISHED1"
    assert other.locator("#screened-out-note").is_hidden()
    # the dashboard's list counts the screen-out, and the pilot who tried the check apart
    preview = httpx.post(f"{server.base}/api/v1/admin/studies/screened/preview", headers=ADMIN, timeout=30).json()
    pilot = new_page(browser, errors)
    join_and_start(pilot, preview["url"] if preview["url"].startswith("http") else f"{server.base}{preview['url']}")
    answer_task(pilot, confidence=None)
    answer_task(pilot, confidence=None, right=True)  # the check's target is not its answer: failed
    pilot.wait_for_selector("#done:not([hidden])")
    assert pilot.locator("#completion-code").inner_text() == "SCREENOUT1"
    sign_in_to_dashboard(page, server)
    headers = page.locator("#studies thead th").all_inner_texts()
    row = page.locator("#studies-body tr", has_text="screened").locator("td").all_inner_texts()
    assert (row[headers.index("Joined (consented)")], row[headers.index("Screened out")]) == ("3 (1 pilot)", "1")


def _goal_position(page, cell: list[int]) -> int:
    from tests.browser_support import goal_cells

    return goal_cells(page).index([float(cell[0]), float(cell[1])])
