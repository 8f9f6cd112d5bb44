"""The study builder (/admin/builder) in real chromium: a researcher draws a 5x5 grid with a
wall, two goals and a trajectory, sees the legibility `legibility score` gives the same path,
sees the API's own validation message for a goal on a wall, edits the JSON and sees the
drawing follow, and saves; axe-core finds nothing serious on the page."""

from __future__ import annotations

import json
import shutil

import httpx
import pytest

from tests.browser_support import (
    DOCS_IMG,
    DOCS_SHOTS,
    SHOTS,
    builder_config,
    builder_messages,
    click_cell,
    empty_grid,
    needs_chromium,
    new_page,
    refusal_messages,
    settled,
    shot,
    sign_in_to_builder,
    start_server,
    wait_until,
)
from tests.factories import ADMIN, run_cli

pytestmark = needs_chromium
TRAJECTORY = [[4, 3], [3, 3], [2, 3], [1, 3], [1, 4], [0, 4]]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "builder")
    yield srv
    srv.stop()


def test_a_researcher_draws_checks_and_saves_a_judgement_study(server, browser, errors, tmp_path):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    sign_in_to_builder(page, server)
    page.get_by_label("Slug").fill("builder-study")
    empty_grid(page, 5, 5)
    # goals: the target at the top right, the other at the top left; a wall in the middle
    click_cell(page, 0, 4)
    click_cell(page, 0, 0)
    page.get_by_label("makes a goal the target").check()
    click_cell(page, 0, 4)
    page.get_by_label("toggles a wall").check()
    click_cell(page, 2, 2)
    page.get_by_label("Prior weight of goal 2").fill("2")
    page.get_by_label("Prior weight of goal 2").press("Tab")
    page.get_by_role("button", name="Add a trajectory").click()
    for row, col in TRAJECTORY:
        click_cell(page, row, col)
    page.get_by_role("button", name="Fill the texts from the template").click()
    settled(page)
    config = builder_config(page)
    env = config["environment"]
    assert (env["rows"], env["cols"], env["start"], env["goals"], env["target"], env["walls"], env["prior"]) == (
        5, 5, [4, 2], [[0, 4], [0, 0]], 0, [[2, 2]], [1, 2])
    assert config["trajectories"][0]["path"] == [[4, 2], *TRAJECTORY]
    # goal 2 on the page is goals[1] in the JSON, and the page says that indices count from 0
    assert page.locator("#goals-body tr").nth(1).locator("td").first.inner_text().strip().endswith("2")
    assert "Goal 1 is goals[0] in the JSON" in page.locator("#goal-index-note").inner_text()
    # the number on the page is `legibility score`'s for the same path
    env_file = tmp_path / "grid.json"
    env_file.write_text(json.dumps(env))
    scored = json.loads(run_cli("score", "--env-file", str(env_file), "--path",
                                json.dumps(config["trajectories"][0]["path"]), "--json").stdout)  # fmt: skip
    shown = page.locator("#items .path-item").first.locator(".legibility").inner_text()
    assert shown.startswith(f"λ = {scored['legibility']:.4f}"), shown
    frontier = json.loads(run_cli("frontier", "--env-file", str(env_file), "--extra", "6", "--json").stdout)
    assert f"frontier at 6 steps: {frontier['frontier'][0]['legibility']:.4f}" in shown
    assert page.locator("#frontier-body tr").count() == 7
    assert builder_messages(page) == [] and "accepts" in page.locator("#config-ok").inner_text()
    assert any("[your name]" in w for w in builder_messages(page, "config-warnings"))  # the template's places to fill
    # a bad config: a wall on goal 2; the page says what the API says
    page.get_by_label("toggles a wall").check()
    click_cell(page, 0, 0)
    settled(page)
    shown_errors = builder_messages(page)
    assert shown_errors == refusal_messages(server, builder_config(page))
    assert shown_errors[0] == "environment: goals[1]: cell [0, 0] is a wall"
    beside = page.locator('#goals-body tr[data-field="environment.goals[1]"] .field-error')
    assert beside.inner_text() == "cell [0, 0] is a wall"  # and beside goal 2's row
    click_cell(page, 0, 0)
    settled(page)
    assert builder_messages(page) == []
    # the JSON drives the drawing too
    edited = builder_config(page)
    edited["environment"]["walls"].append([3, 0])
    page.locator("#config-json").fill(json.dumps(edited, indent=2))
    wait_until(page, "document.querySelectorAll('#grid rect.wall').length === 2")
    assert page.locator('#grid rect.wall[x="0"][y="3"]').count() == 1
    settled(page)
    page.locator("#grid-section").scroll_into_view_if_needed()
    shot(page, "60-builder")
    page.locator("#grid-section").screenshot(path=str(SHOTS / "builder.png"))
    if DOCS_SHOTS:
        shutil.copy(SHOTS / "builder.png", DOCS_IMG / "builder.png")
    # saving: a draft where the server has drafts, else (plain POST) an active study
    page.get_by_role("button", name="Save as a draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    stored = httpx.get(f"{server.base}/api/v1/admin/studies/builder-study", headers=ADMIN, timeout=30).json()
    assert stored["status"] in ("draft", "active")
    assert page.locator("#launch").is_visible() == (stored["status"] == "draft")
    assert "/s/builder-study" in page.locator("#saved-links").inner_text()
    # the template's places still to fill are still said once saved (creation's own warning)
    assert any("[your name]" in w for w in builder_messages(page, "config-warnings"))
    got = httpx.get(f"{server.base}/api/v1/admin/studies/builder-study/config", headers=ADMIN, timeout=30).json()
    assert got["environment"]["walls"] == [[2, 2], [3, 0]] and got["trajectories"][0]["path"][0] == [4, 2]
    shot(page, "61-builder-saved")
    page.context.close()


def test_the_builder_draws_a_preset_and_a_path_by_keyboard(server, browser, errors):
    page = new_page(browser, errors)
    sign_in_to_builder(page, server)
    config = builder_config(page)
    config["environment"] = "env1"
    config["trajectories"] = []
    page.locator("#config-json").fill(json.dumps(config))
    wait_until(page, "document.querySelectorAll('#grid .cell-hit').length === 81")
    page.get_by_role("button", name="Add a trajectory").click()
    grid = page.locator("#grid")
    grid.focus()
    # the cursor starts at the top left; walk to the start's neighbour above, [7, 4], and click it
    for key in ["ArrowDown"] * 7 + ["ArrowRight"] * 4 + ["Enter"]:
        page.keyboard.press(key)
    settled(page)
    assert builder_config(page)["trajectories"][0]["path"] == [[8, 4], [7, 4]]
    assert builder_config(page)["environment"] == "env1"  # drawing a path leaves the preset a preset
    expected = json.loads(run_cli("score", "--env", "env1", "--path", "[[8, 4], [7, 4]]", "--json").stdout)
    assert f"λ = {expected['legibility']:.4f}" in page.locator("#items .legibility").first.inner_text()
    page.context.close()


def test_a_click_on_the_grid_right_after_typing_a_size_is_not_lost(server, browser, errors):
    # Typing a size and clicking the grid at once: the size applies as the field loses focus,
    # which redraws the grid between the press and the release of that same click.
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    sign_in_to_builder(page, server)
    empty_grid(page, 6, 6)
    page.get_by_label("toggles a wall").check()
    page.get_by_label("Rows").fill("7")  # no Tab: the click below takes the focus away
    click_cell(page, 1, 1)
    settled(page)
    env = builder_config(page)["environment"]
    assert (env["rows"], env["cols"], env["walls"]) == (7, 6, [[1, 1]])
    page.get_by_label("Columns").fill("8")
    click_cell(page, 2, 3)
    settled(page)
    env = builder_config(page)["environment"]
    assert (env["rows"], env["cols"], env["walls"]) == (7, 8, [[1, 1], [2, 3]])
    page.context.close()


def test_the_template_fills_the_texts_and_keeps_what_the_researcher_wrote(server, browser, errors):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    sign_in_to_builder(page, server)
    page.get_by_label("Title").fill("Which way is it heading?")
    page.get_by_role("button", name="Fill the texts from the template").click()
    config = builder_config(page)
    assert config["title"] == "Which way is it heading?"
    assert "[your name]" in config["consent_text"] and "robot" in config["instructions_text"]
    assert "kept what you wrote: the title" in page.locator("#texts-status").inner_text()
    # the consent text edited; the mover renamed: the untouched instructions follow, the edits stay
    edited = config["consent_text"].replace("[your name]", "Dr Ada Example")
    page.get_by_label("Consent text").fill(edited)
    page.get_by_label("The study calls the mover").select_option("agent")
    page.get_by_role("button", name="Fill the texts from the template").click()
    config = builder_config(page)
    assert (config["title"], config["consent_text"]) == ("Which way is it heading?", edited)
    assert config["instructions_text"].startswith("An agent moves") and "robot" not in config["instructions_text"]
    assert "the title, the consent text" in page.locator("#texts-status").inner_text()
    # an emptied field takes the template's again
    page.get_by_label("Title").fill("")
    page.get_by_role("button", name="Fill the texts from the template").click()
    page.get_by_label("Consent text").fill("")
    page.get_by_role("button", name="Fill the texts from the template").click()
    assert builder_config(page)["title"] == "Where is the agent going?"
    assert "short clips of an agent moving" in builder_config(page)["consent_text"]
    page.context.close()
