"""A plane judgement study with ``shown_goals`` in a real browser: each participant's page draws
only the goals of their set (discs on the plane and buttons below it, prefix and stop modes), a
number key past them names nothing, and the goal clicked is stored as the environment's goal."""

from __future__ import annotations

import json

import pytest

from tests.browser_support import (
    create,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    start_server,
    stored_responses,
)
from tests.factories import ROOT

pytestmark = needs_chromium

#: The env5 plane (9 x 9, drawn at one page unit per plane unit): goal 0, the target, at (4.5, 7.5)
#: between goal 1 at (1.5, 4.5) and goal 2 at (7.5, 4.5).
ENV5 = json.loads((ROOT / "server/studies/templates/env5_plane_judgement.json").read_text())["environment"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "plane-shown")
    yield srv
    srv.stop()


def _page_place(goal: int) -> tuple[float, float]:
    """Where the page draws the env5 goal: x across, y down from the top (9 - y)."""
    x, y = ENV5["goals"][goal]
    return (x, 9.0 - y)


@pytest.mark.parametrize("mode", ["prefix", "stop"])
def test_a_plane_task_draws_only_the_goals_its_participant_is_shown(server, browser, errors, mode):
    slug = f"plane-shown-{mode}"
    create(server, {"kind": "judgement", "slug": slug, "mode": mode, "environment": ENV5, "prefix_fractions": [0.5],
                    "trajectories": [{"label": "direct", "path": [[4.5, 0.5], [4.5, 7.5]]}],
                    "shown_goals": [[0, 2], [0, 1]], "animation_speed": 8.0 if mode == "prefix" else 1.0})  # fmt: skip
    for n, shown in enumerate([[0, 2], [0, 1]]):
        page = new_page(browser, errors)
        before = {r.response_id for r in stored_responses(server)}
        join_and_start(page, f"{server.base}/s/{slug}?PROLIFIC_PID=shown-{mode}-{n}")
        page.wait_for_selector("#task:not([hidden])")
        discs = page.locator("#grid .goal-disc").evaluate_all(
            "nodes => nodes.map(n => [Number(n.getAttribute('cx')), Number(n.getAttribute('cy'))])"
        )
        # the two goals of the set, in the participant's order; the third is drawn nowhere
        assert sorted(tuple(round(v, 6) for v in d) for d in discs) == sorted(_page_place(g) for g in shown)
        assert page.locator("#choices button").count() == 2
        if mode == "stop":
            page.keyboard.press(" ")
        page.wait_for_selector("#choices button:not([disabled])")
        shot(page, f"plane-shown-{mode}-{n}")
        page.keyboard.press("3")  # there is no goal 3 on this page: nothing is chosen
        assert page.locator("#choices button[aria-pressed='true']").count() == 0
        # click the goal that is not the target: the disc drawn at the set's other goal
        other = next(i for i, d in enumerate(discs) if tuple(round(v, 6) for v in d) == _page_place(shown[1]))
        page.locator("#choices button").nth(other).click()
        page.wait_for_selector("#done:not([hidden])")
        new = [r for r in stored_responses(server) if r.response_id not in before]
        assert [r.goal for r in new] == [shown[1]]  # stored as the environment's goal
        page.close()
