"""Issue 14, participant pages, in real chromium at 1280x800 and on a phone: what the
participant reads and sees on every screen, each screen screenshotted and checked with
axe-core (zero serious or critical violations)."""

from __future__ import annotations

import time

import pytest

from server.db import Database
from server.studies.demo import ensure_demo_studies
from tests.browser_support import (
    DESKTOP,
    PHONE,
    answer_task,
    create,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    start_server,
    study_config,
    wait_until,
)

pytestmark = needs_chromium

VIEWPORTS = {"desktop": {"viewport": DESKTOP}, "phone": PHONE}
#: Common screens beyond the two every test uses: a 1366x768 laptop and a small 360x640 phone.
MORE_SCREENS = {
    "laptop-1366": {"viewport": {"width": 1366, "height": 768}},
    "small-phone": {**PHONE, "viewport": {"width": 360, "height": 640}},
}
STOP_PATH = [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "pages")
    yield srv
    srv.stop()


#: The page of a study that does not exist (a 404), which chromium logs.
ALSO_EXPECTED = ("status of 404",)


def answer_area_fits(page) -> dict:
    """Where the answer controls are, relative to the first screen (no scrolling)."""
    return page.evaluate(
        """() => {
          const boxes = [...document.querySelectorAll('#choices button, #confidence-buttons button, #replay:not([hidden]),'
                                                   + ' #stop:not([hidden]), #grid')].map((e) => e.getBoundingClientRect());
          const conf = [...document.querySelectorAll('#confidence-buttons button')].map((e) => e.getBoundingClientRect().top);
          return { scrollY: window.scrollY, bottom: Math.max(...boxes.map((b) => b.bottom)), height: window.innerHeight,
                   right: Math.max(...boxes.map((b) => b.right)), width: window.innerWidth,
                   confidenceRows: new Set(conf.map(Math.round)).size,
                   overflow: document.documentElement.scrollWidth > window.innerWidth };
        }"""
    )


@pytest.mark.parametrize("viewport", [*VIEWPORTS, *MORE_SCREENS])
@pytest.mark.parametrize("mode", ["prefix", "stop"])
def test_the_whole_answer_area_is_on_the_first_screen(server, browser, errors, viewport, mode):
    slug = f"fit-{mode}-{viewport}"
    if mode == "stop":
        # 300 ms a step: slow enough to press Stop before the motion ends on a busy machine
        create(server, {"kind": "judgement", "slug": slug, "mode": "stop", "trajectories": [{"path": STOP_PATH}],
                        "ask_confidence": True, "tasks_per_participant": 1, "animation_step_ms": 300})  # fmt: skip
    else:
        create(server, study_config(slug, server.port, practice=[], animation_step_ms=40))
    page = new_page(browser, errors, **{**VIEWPORTS, **MORE_SCREENS}[viewport])
    join_and_start(page, f"{server.base}/s/{slug}?PROLIFIC_PID=fit")
    page.wait_for_selector("#task:not([hidden])")
    if mode == "stop":
        page.get_by_role("button", name="Stop (space)").click()
    page.wait_for_selector("#choices button:not([disabled])")
    page.locator("#choices button").first.click()
    page.wait_for_selector("#confidence:not([hidden])")
    fit = answer_area_fits(page)
    assert fit["scrollY"] == 0 and not fit["overflow"], fit
    assert fit["bottom"] <= fit["height"] and fit["right"] <= fit["width"], fit
    assert fit["confidenceRows"] == 1, "the seven confidence buttons share one row"
    shot(page, f"30-fit-{mode}-{viewport}")
    page.context.close()


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_the_agent_looks_like_no_goal_and_leaves_the_start_label_readable(server, browser, errors, viewport):
    # this path passes through every side of the start cell's neighbourhood
    create(server, {"kind": "judgement", "slug": f"agent-look-{viewport}", "mode": "prefix", "prefix_fractions": [1.0],
                    "trajectories": [{"path": [[8, 4], [7, 4], [7, 3], [8, 3], [8, 4], [8, 5], [7, 5], [6, 5], [5, 5]]}],
                    "tasks_per_participant": 1, "animation_step_ms": 30})  # fmt: skip
    page = new_page(browser, errors, **VIEWPORTS[viewport])
    join_and_start(page, f"{server.base}/s/agent-look-{viewport}?PROLIFIC_PID=look")
    page.wait_for_selector("#choices button:not([disabled])")
    look = page.evaluate(
        """() => {
          const agent = document.querySelector('#grid .agent');
          const trail = document.querySelector('#grid .trail');
          const label = document.querySelector('#grid .start-label');
          const goals = [...document.querySelectorAll('#grid .goal-disc')];
          const box = label.getBBox();
          let covered = 0;
          for (let i = 0; i <= 4; i++) for (let j = 0; j <= 4; j++) {
            const p = new DOMPoint(box.x + box.width * i / 4, box.y + box.height * j / 4);
            if (trail.isPointInStroke(p) || agent.isPointInFill(p) || agent.isPointInStroke(p)) covered++;
          }
          return { agentShape: agent.tagName, agentFill: getComputedStyle(agent).fill,
                   trailStroke: getComputedStyle(trail).stroke, goalShapes: goals.map((g) => g.tagName),
                   goalFills: goals.map((g) => getComputedStyle(g).fill), covered,
                   labelOnTop: label.parentNode.lastElementChild === label };
        }"""
    )
    assert look["agentShape"] == "polygon" and set(look["goalShapes"]) == {"circle"}
    assert look["agentFill"] not in look["goalFills"] and look["trailStroke"] not in look["goalFills"]
    assert look["covered"] == 0 and look["labelOnTop"], look
    shot(page, f"31-agent-and-start-label-{viewport}")
    page.context.close()


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_progress_counts_practice_and_attention_screens(server, browser, errors, viewport):
    create(server, study_config(f"progress-{viewport}", server.port, tasks_per_participant=3, questionnaire=[], animation_step_ms=30,
                                attention_checks={"items": [{"path": [[8, 4], [7, 4], [7, 3], [6, 3]], "goal": 1}],
                                                  "every": 2, "max_failures": 2}))  # fmt: skip
    page = new_page(browser, errors, **VIEWPORTS[viewport])
    join_and_start(page, f"{server.base}/s/progress-{viewport}?PROLIFIC_PID=prog")
    seen = []
    for _ in range(5):  # 1 practice + 3 tasks + 1 attention check = 5 screens
        page.wait_for_selector("#task:not([hidden])")
        seen.append(page.locator("#progress-text").inner_text())
        answer_task(page)
        wait_until(
            page, f"!document.querySelector('#progress-text').textContent.startsWith('{len(seen) - 1} of')"
        )
    page.wait_for_selector("#done:not([hidden])")
    assert seen == [f"{i} of 5 done" for i in range(5)]
    assert page.locator("#progress-text").inner_text() == "5 of 5 done"
    assert page.locator(".progress").get_attribute("aria-valuenow") == "100"
    page.context.close()


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_instructions_of_a_stop_study_name_the_stop_button_and_the_space_bar(
    server, browser, errors, viewport
):
    create(server, {"kind": "judgement", "slug": f"stop-words-{viewport}", "mode": "stop", "trajectories": [{"path": STOP_PATH}],
                    "tasks_per_participant": 1})  # fmt: skip
    page = new_page(browser, errors, **VIEWPORTS[viewport])
    page.goto(f"{server.base}/s/stop-words-{viewport}?PROLIFIC_PID=words")
    page.get_by_role("button", name="I agree").click()
    page.wait_for_selector("#instructions:not([hidden])")
    text = page.locator("#instructions").inner_text()
    assert "Stop" in text and "space bar" in text
    shot(page, f"32-stop-instructions-{viewport}")
    page.context.close()


def test_replay_and_the_studys_animation_speed(server, browser, errors):
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]
    for slug, ms in (("slow", 300), ("quick", 40)):
        create(server, {"kind": "judgement", "slug": slug, "mode": "prefix", "prefix_fractions": [0.9],
                        "trajectories": [{"path": path}], "tasks_per_participant": 1, "animation_step_ms": ms})  # fmt: skip
    durations = {}
    page = new_page(browser, errors)
    for slug in ("slow", "quick"):
        join_and_start(page, f"{server.base}/s/{slug}?PROLIFIC_PID=speed")
        page.wait_for_selector("#task:not([hidden])")
        started = time.monotonic()
        page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
        durations[slug] = time.monotonic() - started
    steps = 8  # 90 % of a 9-step path
    assert durations["slow"] >= steps * 0.3 * 0.9, durations
    assert durations["quick"] < durations["slow"] / 2, durations
    # the replay draws the snippet again from the start
    page.get_by_role("button", name="Replay").click()
    points = page.evaluate("document.querySelector('#grid .trail').getAttribute('points').split(' ').length")
    assert points < steps + 1
    page.wait_for_selector("#choices button:not([disabled])")
    assert (
        page.evaluate("document.querySelector('#grid .trail').getAttribute('points').split(' ').length")
        == steps + 1
    )
    page.context.close()


def test_a_stopped_snippet_can_be_replayed_up_to_the_stop(server, browser, errors):
    create(server, {"kind": "judgement", "slug": "stop-replay", "mode": "stop", "trajectories": [{"path": STOP_PATH}],
                    "tasks_per_participant": 1, "animation_step_ms": 120})  # fmt: skip
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/stop-replay?PROLIFIC_PID=replay")
    page.wait_for_selector("#task:not([hidden])")
    assert page.locator("#replay").is_hidden()
    time.sleep(0.5)
    page.keyboard.press(" ")
    page.wait_for_selector("#replay:not([hidden])")
    shown = page.evaluate("document.querySelector('#grid .trail').getAttribute('points')")
    page.get_by_role("button", name="Replay").click()
    trail = "document.querySelector('#grid .trail').getAttribute('points')"
    assert page.evaluate(trail) != shown  # it starts again from S...
    wait_until(page, f"{trail} === {shown!r}")  # ...and stops where the participant stopped
    time.sleep(0.5)
    assert page.evaluate(trail) == shown
    page.context.close()


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_declining_returns_to_the_platform_and_survives_a_reload(server, browser, errors, viewport):
    url = f"http://127.0.0.1:{server.port}/api/v1/health?cc=NOCONSENT"
    create(server, study_config(f"decline-{viewport}", server.port, no_consent_url=url))
    page = new_page(browser, errors, **VIEWPORTS[viewport])
    page.goto(f"{server.base}/s/decline-{viewport}?PROLIFIC_PID=no-thanks")
    page.get_by_role("button", name="I do not agree").click()
    page.wait_for_selector("#declined:not([hidden])")
    assert page.locator("#declined-redirect-link").get_attribute("href") == url
    shot(page, f"33-declined-{viewport}")
    page.reload()  # still declined: no consent form again
    page.wait_for_selector("#declined:not([hidden])")
    assert page.locator("#consent").is_hidden()
    page.wait_for_url("**/api/v1/health?cc=NOCONSENT", timeout=15_000)
    # a mistaken click can be undone
    page.goto(f"{server.base}/s/decline-{viewport}?PROLIFIC_PID=no-thanks")
    page.get_by_role("button", name="I changed my mind").click()
    page.wait_for_selector("#consent:not([hidden])")
    page.context.close()


def test_a_no_consent_url_must_be_a_web_address(server):
    import httpx

    from tests.factories import ADMIN

    config = study_config("bad-no-consent", server.port, no_consent_url="javascript:alert(1)")
    response = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=30)
    assert response.status_code == 422
    assert "no_consent_url" in response.text


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_the_demos_end_with_a_code_a_receipt_and_a_redirect(server, browser, errors, viewport):
    db = Database(server.url)
    ensure_demo_studies(db)
    db.dispose()
    page = new_page(browser, errors, **VIEWPORTS[viewport])
    page.route(
        "https://app.prolific.com/**", lambda route: route.fulfill(body="Prolific", content_type="text/plain")
    )
    join_and_start(page, f"{server.base}/s/demo-judgement?PROLIFIC_PID=demo-{viewport}")
    for _ in range(3):
        page.wait_for_selector("#choices button:not([disabled])", timeout=30_000)
        page.locator("#choices button").first.click()
        page.locator("#confidence-buttons button").nth(3).click()
        wait_until(
            page,
            "document.querySelector('#task').hidden || document.querySelector('#choices button[disabled]')",
        )
    page.wait_for_selector("#done:not([hidden])")
    text = page.locator("#done").inner_text()
    assert "paste it into the completion-code box" in text
    assert "Keep it" in text and "send it to the researcher" in text
    assert (
        page.locator("#redirect-link")
        .get_attribute("href")
        .startswith("https://app.prolific.com/submissions/complete?cc=")
    )
    shot(page, f"34-done-{viewport}")
    page.wait_for_url("https://app.prolific.com/**", timeout=15_000)
    page.context.close()


def test_every_other_screen_passes_axe(server, browser, errors):
    """The screens the other tests do not reach: wait, withdrawn, error, and the landing page.
    A request the waiting page had in flight when it withdrew is refused 410 withdrawn (the page
    shows its withdrawn screen for it, as for another device's): chromium logs that refusal."""
    errors.expected += ("status of 410",)
    create(server, study_config("screens", server.port, practice=[], conditions=[{"observer": "human", "runs": 1}],
                                animation_step_ms=30))  # fmt: skip
    first = new_page(browser, errors)
    join_and_start(first, f"{server.base}/s/screens?PROLIFIC_PID=first")
    first.wait_for_selector("#task:not([hidden])")  # holds the only snippet
    second = new_page(browser, errors, **PHONE)
    join_and_start(second, f"{server.base}/s/screens?PROLIFIC_PID=second")
    second.wait_for_selector("#wait:not([hidden])")
    shot(second, "35-wait-phone")
    second.once("dialog", lambda dialog: dialog.accept())
    second.get_by_role("button", name="Withdraw from the study").click()
    second.wait_for_selector("#withdrawn:not([hidden])")
    shot(second, "36-withdrawn-phone")
    second.reload()  # still withdrawn, whatever the server says to the old token now
    second.wait_for_selector("#withdrawn:not([hidden])")
    second.goto(f"{server.base}/s/no-such-study")
    second.wait_for_selector("#error:not([hidden])")
    assert "not found" in second.locator("#error-text").inner_text()
    shot(second, "37-error-phone")
    first.goto(f"{server.base}/")
    links = {a.get_attribute("href") for a in first.locator("a").all()}
    assert {"/admin", "/docs"} <= links
    shot(first, "38-landing")
    first.context.close()
    second.context.close()


def test_the_landing_page_shows_the_demo_links_only_when_the_demos_exist(tmp_path_factory, browser, errors):
    srv = start_server(tmp_path_factory, "landing")
    try:
        page = new_page(browser, errors)
        page.goto(f"{srv.base}/")
        wait_until(page, "document.body.dataset.demos === 'checked'")
        demo_links = page.locator("a[href^='/s/demo-']").all()
        assert len(demo_links) == 3 and not any(link.is_visible() for link in demo_links)  # no demo here
        assert "LEGIBILITY_ADMIN_TOKEN" in page.locator("main").inner_text()
        db = Database(srv.url)
        ensure_demo_studies(db)
        db.dispose()
        page.reload()
        wait_until(page, "document.body.dataset.demos === 'checked'")
        for slug in ("demo-learning", "demo-judgement", "demo-plane"):
            assert page.locator(f"a[href^='/s/{slug}?']").is_visible(), slug
        page.context.close()
    finally:
        srv.stop()


def _luminance(colour: str) -> float:
    rgb = colour.strip()
    if rgb.startswith("rgb"):
        values = [int(v) / 255 for v in rgb[rgb.index("(") + 1 : -1].split(",")[:3]]
    else:
        values = [int(rgb[i : i + 2], 16) / 255 for i in (1, 3, 5)]
    lin = [v / 12.92 if v <= 0.03928 else ((v + 0.055) / 1.055) ** 2.4 for v in values]
    return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]


def _contrast(a: str, b: str) -> float:
    la, lb = sorted((_luminance(a), _luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def test_every_goal_colour_keeps_its_number_readable_and_none_is_the_agents(server, browser, errors):
    from server.participants.identity import PALETTE

    goals = [[0, 0], [0, 2], [0, 4], [0, 6], [0, 8], [2, 0], [2, 8], [4, 0]]
    assert len(goals) == len(PALETTE)  # every colour of the palette is on screen
    env = {"name": "eight", "rows": 9, "cols": 9, "start": [8, 4], "goals": goals}
    create(server, {"kind": "judgement", "slug": "palette", "environment": env, "prefix_fractions": [1.0],
                    "trajectories": [{"path": [[8, 4], [7, 4], [6, 4]]}], "tasks_per_participant": 1,
                    "animation_step_ms": 30})  # fmt: skip
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/palette?PROLIFIC_PID=colours")
    page.wait_for_selector("#choices button:not([disabled])")
    pairs = page.evaluate(
        """() => [...document.querySelectorAll('#grid .goal')].map((g) => [
              getComputedStyle(g.querySelector('circle')).fill, getComputedStyle(g.querySelector('text')).fill])"""
    )
    agent = page.evaluate("getComputedStyle(document.querySelector('#grid .agent')).fill")
    assert len(pairs) == len(PALETTE)
    for disc, number in pairs:
        assert _contrast(disc, number) >= 4.5, (disc, number)  # WCAG AA for the goal's number
        assert _contrast(disc, agent) >= 3, (disc, agent)  # the agent stands apart from every goal
    shot(page, "39-every-goal-colour")
    page.context.close()
