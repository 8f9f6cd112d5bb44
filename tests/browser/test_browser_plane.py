"""Plane judgement studies in a real browser: the plane drawn with its obstacle and coloured goals,
the agent moving smoothly at the study's speed (several animation frames at different places,
at that speed), stop-when-you-know with the stop recorded, prefix mode with a confidence, the
keyboard alone, axe on each screen; and the dashboard's trajectory upload."""

from __future__ import annotations

import itertools
import json
import math

import pytest

from tests.browser_support import (
    PHONE,
    SQUARE_PLANE,
    agent_frames,
    create,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    start_server,
    stored_responses,
    wait_until,
)
from tests.factories import ADMIN_TOKEN

pytestmark = needs_chromium
#: The dashboard test's bad upload is refused on purpose (422).
ALSO_EXPECTED = ("status of 422",)

PLANE = SQUARE_PLANE
#: Left of the square, then up to the target; its first segment is 2.92 long.
PATH = [[5, 0.5], [3.5, 3], [3, 8]]
#: The page draws the plane at 9 page units per 10 plane units (9 per its shorter side).
SCALE = 0.9


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "plane")
    yield srv
    srv.stop()


def _start(page, url: str) -> None:
    join_and_start(page, url)
    page.wait_for_selector("#task:not([hidden])")



def test_stop_when_you_know_on_a_plane_moves_smoothly_and_records_the_stop(server, browser, errors):
    create(server, {"kind": "judgement", "slug": "plane-stop", "mode": "stop", "environment": PLANE,
                    "trajectories": [{"path": PATH}], "animation_speed": 1.0, "ask_confidence": True})  # fmt: skip
    page = new_page(browser, errors)
    before = {r.response_id for r in stored_responses(server)}
    _start(page, f"{server.base}/s/plane-stop?PROLIFIC_PID=plane-1")
    # the plane: the square obstacle and two goals in the server's palette, drawn alike
    assert page.locator("#grid polygon.wall").count() == 1
    colours = page.locator("#grid .goal-disc").evaluate_all("nodes => nodes.map(n => n.getAttribute('fill'))")
    assert len(set(colours)) == 2
    frames = agent_frames(page)
    places = {(round(x, 4), round(y, 4)) for _, x, y in frames}
    assert len(places) >= 8, f"the agent should move on (nearly) every frame: {frames}"
    # constant speed: page distance over time is the study's speed, at the page's scale
    (t0, x0, y0), (t1, x1, y1) = frames[0], frames[-1]
    speed = math.hypot(x1 - x0, y1 - y0) / ((t1 - t0) / 1000) / SCALE
    assert 0.75 < speed < 1.25, f"{speed:.3f} plane units per second, not 1"
    # between two frames the agent moves a little: smooth, not from waypoint to waypoint
    steps = [math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in itertools.pairwise(frames)]
    assert max(steps) < 0.2
    page.keyboard.press(" ")  # stop: the space bar
    page.wait_for_selector("#choices button:not([disabled])")
    shot(page, "plane-01-stopped")
    page.keyboard.press("1")
    page.wait_for_selector("#confidence:not([hidden])")
    shot(page, "plane-02-stop-confidence")
    page.keyboard.press("6")
    page.wait_for_selector("#done:not([hidden])")
    new = [r for r in stored_responses(server) if r.response_id not in before]
    assert len(new) == 1
    # stopped early in the first segment (2.92 of the 7.94 long path, after about a second)
    assert 0 < new[0].fraction_shown < 2.92 / 7.94 and new[0].stop_time_ms > 0 and new[0].confidence == 6
    assert new[0].stop_time_ms / 1000 == pytest.approx(new[0].fraction_shown * 7.94, abs=0.6)


def test_prefix_mode_on_a_plane_stops_at_the_fraction_on_a_phone(server, browser, errors):
    create(server, {"kind": "judgement", "slug": "plane-prefix", "environment": PLANE, "prefix_fractions": [0.5],
                    "trajectories": [{"path": PATH}], "animation_speed": 8.0, "ask_confidence": True})  # fmt: skip
    page = new_page(browser, errors, **PHONE)
    before = {r.response_id for r in stored_responses(server)}
    _start(page, f"{server.base}/s/plane-prefix?PROLIFIC_PID=plane-2")
    assert page.locator("#stop").is_hidden() and page.locator("#replay").is_visible()
    page.wait_for_selector("#choices button:not([disabled])")
    # the motion ends half way along the path: on the second segment at (3.395, 4.049)
    transform = page.locator("#grid .agent").get_attribute("transform")
    x, y = (float(v) for v in transform.removeprefix("translate(").removesuffix(")").split())
    assert (x, y) == pytest.approx((3.39505 * SCALE, (10 - 4.04950) * SCALE), abs=1e-3)
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "no sideways scrolling"
    shot(page, "plane-03-prefix-phone")
    page.locator("#grid .goal").first.click()  # a goal on the plane itself
    page.locator("#confidence-buttons button").nth(4).click()
    page.wait_for_selector("#done:not([hidden])")
    new = [r for r in stored_responses(server) if r.response_id not in before]
    assert len(new) == 1 and new[0].fraction_shown == 0.5 and new[0].confidence == 5


def test_the_dashboard_imports_trajectories_from_files(server, browser, errors, tmp_path):
    config = {"kind": "judgement", "slug": "plane-upload", "environment": PLANE, "mode": "stop"}
    good, bad = tmp_path / "left.csv", tmp_path / "through.json"
    good.write_text("x,y,t\n5,0.5,0\n3.5,3,1.5\n3,8,4\n")
    bad.write_text(json.dumps([[5, 0.5], [5, 8]]))
    page = new_page(browser, errors)
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.get_by_role("button", name="Plane judgement template").click()
    assert json.loads(page.locator("#config").input_value())["environment"]["kind"] == "plane"
    page.locator("#config").fill(json.dumps(config))
    page.get_by_label("Import trajectories").set_input_files([str(good)])
    wait_until(page, "document.getElementById('config-ok').textContent.includes('1 trajectories')")
    imported = json.loads(page.locator("#config").input_value())
    assert imported["trajectories"] == [{"label": "left", "path": [[5, 0.5, 0], [3.5, 3, 1.5], [3, 8, 4]]}]
    shot(page, "plane-04-dashboard-import")
    page.get_by_label("Import trajectories").set_input_files([str(good), str(bad)])
    wait_until(page, "document.getElementById('config-errors').textContent.length > 0")
    assert "trajectories[1].path: segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0" in page.locator("#config-errors").inner_text()
    assert json.loads(page.locator("#config").input_value()) == imported  # a refused upload changes nothing
    page.get_by_role("button", name="Create and start at once").click()
    wait_until(page, "document.getElementById('config-ok').textContent.startsWith('Created')")
    # the judgement panel of the plane study: its trajectory, 4 s long (its own times), played all but its arrival
    page.locator("#studies-body a", has_text="plane-upload").click()
    page.wait_for_selector("#study:not([hidden])")
    wait_until(page, "document.querySelectorAll('#prefixes-body tr').length === 1")
    assert page.locator("#trajectories-body td").nth(1).inner_text() == "4"
    assert "(whole; stopped at – on average)" in page.locator("#prefixes-body").inner_text()
    shot(page, "plane-05-dashboard-panel")
    page.context.close()
