"""A learning study on a plane in a real browser: a person's learning snippet plays as smooth
motion along the lattice cells' centres (several animation frames at different places, each on
the snippet's polyline), the answer is a goal, stored; and the dashboard draws a run's greedy
trajectory on the plane with the lattice's resolution in its caption."""

from __future__ import annotations

import json
import math
from itertools import pairwise

import httpx
import pytest

from tests.browser_support import (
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
from tests.factories import ADMIN, ADMIN_TOKEN

pytestmark = needs_chromium

PLANE = SQUARE_PLANE
#: The page draws the plane at 9 page units per 10 plane units (9 per its shorter side).
SCALE = 0.9


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "plane-learning")
    yield srv
    srv.stop()


def on_polyline(point: tuple[float, float], points: list[list[float]]) -> float:
    """The distance from ``point`` to the polyline through ``points``."""
    best = math.inf
    for (x0, y0), (x1, y1) in pairwise(points):
        dx, dy = x1 - x0, y1 - y0
        u = 0.0 if dx == dy == 0 else max(0.0, min(1.0, ((point[0] - x0) * dx + (point[1] - y0) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(point[0] - x0 - u * dx, point[1] - y0 - u * dy))
    return best


def test_a_learning_snippet_on_a_plane_moves_smoothly_along_the_lattice_centres(server, browser, errors):
    create(server, {"kind": "learning", "slug": "plane-learning", "environment": PLANE, "resolution": 1.0,
                    "episodes": 2, "conditions": [{"observer": "human", "runs": 1}, {"observer": "Q-OBS-P", "runs": 1}],
                    "human_feedback": {"judged_episodes": [0]}, "tasks_per_participant": 1,
                    "animation_speed": 1.0})  # fmt: skip
    page = new_page(browser, errors)
    before = {r.response_id for r in stored_responses(server)}
    join_and_start(page, f"{server.base}/s/plane-learning?PROLIFIC_PID=plane-learner")
    page.wait_for_selector("#task:not([hidden])")
    assert page.locator("#grid polygon.wall").count() == 1 and page.locator("#grid .goal-disc").count() == 2
    frames = agent_frames(page)
    places = [(x / SCALE, 10 - y / SCALE) for _, x, y in frames]  # back to the plane's coordinates
    assert len({(round(x, 4), round(y, 4)) for x, y in places}) >= 8, f"the agent should move on every frame: {frames}"
    steps = [math.dist(a, b) for a, b in pairwise(places)]
    assert max(steps) < 0.2, "smooth: a little way each frame, not from centre to centre"
    shot(page, "plane-learning-01-snippet")
    page.wait_for_selector("#choices button:not([disabled])")
    page.locator("#choices button").first.click()
    page.wait_for_selector("#done:not([hidden])")
    new = [r for r in stored_responses(server) if r.response_id not in before]
    assert len(new) == 1 and new[0].kind == "learning"
    exported = httpx.get(f"{server.base}/api/v1/admin/studies/plane-learning/export?format=json", headers=ADMIN,
                         timeout=30).json()  # fmt: skip
    snippet = next(s for s in exported["snippets"] if s["snippet"] == new[0].snippet_id)
    centres = json.loads(snippet["cells"])
    # the frames lie on the snippet's polyline through the lattice cells' centres (side 1 from the start)
    assert centres[0] == [5.0, 0.5] and all(float(x - 5).is_integer() and float(y - 0.5).is_integer() for x, y in centres)
    assert max(on_polyline(p, centres) for p in places) < 1e-3


def test_the_dashboard_draws_a_plane_runs_greedy_trajectory(server, browser, errors):
    create(server, {"kind": "learning", "slug": "plane-dashboard", "environment": PLANE, "resolution": 1.0,
                    "episodes": 5, "conditions": [{"observer": "Q-OBS-P", "runs": 1}]})  # fmt: skip
    page = new_page(browser, errors)
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.locator("#studies-body a", has_text="plane-dashboard").click()
    page.wait_for_selector("#study:not([hidden])")
    wait_until(page, "document.querySelectorAll('#runs-body tr').length > 0")
    page.locator("#runs-body tr").first.get_by_role("button").click()
    wait_until(page, "document.getElementById('run-caption').textContent.includes('greedy trajectory')")
    assert "on the plane's lattice of resolution 1" in page.locator("#run-caption").inner_text()
    assert page.locator("#run-grid polygon.wall").count() == 1  # the plane's obstacle, not a grid
    assert page.locator("#run-grid polyline.trail").get_attribute("points")
    shot(page, "plane-learning-02-dashboard-run")
