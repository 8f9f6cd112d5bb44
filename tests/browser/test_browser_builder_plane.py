"""The study builder on a plane, in real chromium: a researcher picks the plane, sizes it, places
the start and two goals, draws a square obstacle corner by corner and two trajectories waypoint by
waypoint, all by clicks; the stored study is what was drawn, each trajectory's λ is `legibility
score`'s, and the preview's participant page plays the motion. A self-crossing obstacle shows the
server's own refusal beside that obstacle; the keyboard places a goal; a trajectory file is
imported as the dashboard does."""

from __future__ import annotations

import json

import httpx
import pytest

from tests.browser_support import (
    DOCS_IMG,
    DOCS_SHOTS,
    agent_frames,
    builder_config,
    builder_messages,
    click_point,
    join_and_start,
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
#: The import test's bad file is refused on purpose (422).
ALSO_EXPECTED = ("status of 422",)

#: A 12 x 10 plane: the start low in the middle, goal 1 top left, goal 2 (the target) top right,
#: the square [5, 7] x [4, 6] between.
START, GOALS, SQUARE = [6, 1], [[3, 8.5], [9, 8.5]], [[5, 4], [7, 4], [7, 6], [5, 6]]
#: Round the square on its left, then up to the target; and straight up its right side.
LEFT, RIGHT = [[4, 3], [4, 7], [9, 8.5]], [[7.5, 2], [8.5, 6.5], [9, 8.5]]

@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "builder-plane")
    yield srv
    srv.stop()


def open_plane(page, server) -> None:
    sign_in_to_builder(page, server)
    page.get_by_label("Kind of workspace").select_option("plane")
    wait_until(page, "document.querySelector('#grid rect.plane-edge') !== null")
    settled(page)


def draw(page, tool: str, points) -> None:
    page.get_by_label(tool).check()
    for x, y in points:
        click_point(page, x, y)


def test_a_researcher_builds_a_plane_judgement_study_by_clicks(server, browser, errors, tmp_path):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 1000})
    open_plane(page, server)
    page.get_by_label("Slug").fill("plane-built")
    page.get_by_role("button", name="Clear the plane").click()
    page.get_by_label("Width").fill("12")
    page.get_by_label("Rationality").fill("1.5")
    draw(page, "moves the start", [START])
    draw(page, "adds or removes a goal", GOALS)
    draw(page, "makes a goal the target", [GOALS[1]])
    draw(page, "adds a corner", SQUARE)
    assert page.locator("#grid .draft-corner").count() == 4  # not in the config until closed
    assert builder_config(page)["environment"]["obstacles"] == []
    click_point(page, *SQUARE[0])  # its first corner again closes it
    page.get_by_label("Prior weight of goal 1").fill("0.25")
    page.get_by_label("Prior weight of goal 2").fill("0.75")
    for waypoints in (LEFT, RIGHT):
        page.get_by_role("button", name="Add a trajectory").click()
        draw(page, "draws the selected path", waypoints[:-1])
        click_point(page, waypoints[-1][0] + 0.2, waypoints[-1][1] - 0.2)  # near the target: it ends on it
    page.get_by_label("Mode").select_option("stop")
    page.get_by_label("Animation speed").fill("3")
    page.get_by_role("button", name="Fill the texts from the template").click()
    settled(page)
    assert builder_messages(page) == [] and "accepts" in page.locator("#config-ok").inner_text()
    drawn = {"kind": "plane", "name": "my-plane", "width": 12, "height": 10, "start": START, "goals": GOALS,
             "target": 1, "obstacles": [SQUARE], "prior": [0.25, 0.75], "rationality": 1.5}  # fmt: skip
    config = builder_config(page)
    assert config["environment"] == drawn
    assert [t["path"] for t in config["trajectories"]] == [[START, *LEFT], [START, *RIGHT]]
    assert "in a field" in config["instructions_text"]
    # the λ beside each trajectory is `legibility score`'s, and the drawing shows P(target) at each waypoint
    env_file = tmp_path / "plane.json"
    env_file.write_text(json.dumps(drawn))
    for i, path in enumerate([[START, *LEFT], [START, *RIGHT]]):
        scored = json.loads(run_cli("score", "--env-file", str(env_file), "--path", json.dumps(path), "--json").stdout)
        shown = page.locator("#items .path-item").nth(i).locator(".legibility").inner_text()
        assert shown.startswith(f"λ = {scored['legibility']:.4f}; length {scored['length']:.2f}"), shown
    titles = page.locator("#grid .waypoint title").evaluate_all("nodes => nodes.map((n) => n.textContent)")
    assert len(titles) == 4 and titles[-1].endswith(f"P(target) = {scored['target_probability'][-1]:.2f}")
    labels = page.locator("#grid text.waypoint-p").all_text_contents()
    assert labels == [f"{p:.2f}" for p in scored["target_probability"]]
    page.locator("#grid-section").scroll_into_view_if_needed()
    shot(page, "62-builder-plane")
    if DOCS_SHOTS:
        page.locator("#grid-section").screenshot(path=str(DOCS_IMG / "builder-plane.png"))
    page.get_by_role("button", name="Save as a draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    stored = httpx.get(f"{server.base}/api/v1/admin/studies/plane-built/config", headers=ADMIN, timeout=30).json()
    assert stored["environment"] == drawn
    assert [(t["label"], t["path"]) for t in stored["trajectories"]] == [
        ("trajectory 1", [START, *LEFT]), ("trajectory 2", [START, *RIGHT])]
    assert (stored["mode"], stored["animation_speed"]) == ("stop", 3)
    if not page.locator("#preview").is_visible():
        pytest.skip("this server has no drafts, so no preview link")  # the config was checked above
    # the preview: the participant page plays one of the trajectories on the plane drawn
    page.get_by_role("button", name="Preview").click()
    link = page.locator("#saved-links a", has_text="Open the preview")
    link.wait_for()
    participant = page.context.new_page()
    errors.watch(participant)
    join_and_start(participant, link.get_attribute("href"))
    participant.wait_for_selector("#task:not([hidden])")
    assert participant.locator("#grid polygon.wall").count() == 1 and participant.locator("#grid .goal").count() == 2
    frames = agent_frames(participant)
    assert len({(x, y) for _, x, y in frames}) >= 8, f"the agent should move on (nearly) every frame: {frames}"
    shot(participant, "63-builder-plane-preview")
    page.context.close()


def test_a_self_crossing_obstacle_shows_the_servers_refusal_beside_it(server, browser, errors, tmp_path):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 1000})
    open_plane(page, server)
    page.get_by_role("button", name="Add a trajectory").click()
    draw(page, "draws the selected path", [[2, 9]])  # left of the square, to the target
    settled(page)
    assert builder_messages(page) == []
    draw(page, "adds a corner", [[1, 1], [3, 3], [3, 1], [1, 3]])
    page.get_by_role("button", name="Close the obstacle").click()
    settled(page)
    config = builder_config(page)
    assert config["environment"]["obstacles"][1] == [[1, 1], [3, 3], [3, 1], [1, 3]]
    listed = builder_messages(page)
    assert listed == refusal_messages(server, config)
    assert listed[0].startswith("environment: obstacles[1]: not a simple polygon")
    beside = page.locator('#obstacles [data-field="environment.obstacles[1]"] .field-error')
    assert beside.inner_text() == listed[0].removeprefix("environment: obstacles[1]: ")
    assert page.locator('#obstacles [data-field="environment.obstacles[0]"] .field-error').count() == 0
    shot(page, "64-builder-plane-refusal")
    # undo and delete: the corner of an open obstacle, then the bad obstacle itself
    draw(page, "adds a corner", [[1, 8], [2, 8]])
    page.get_by_role("button", name="Undo the last corner").click()
    assert page.locator("#grid .draft-corner").count() == 1
    page.get_by_role("button", name="Delete obstacle 2").click()
    settled(page)
    assert builder_messages(page) == [] and page.locator(".field-error").count() == 0
    assert len(builder_config(page)["environment"]["obstacles"]) == 1
    # the keyboard: the cursor starts at the start [5, 0.5]; Shift+arrow moves it ten steps (1)
    page.get_by_label("adds or removes a goal").check()
    page.locator("#grid").focus()
    for key in ["Shift+ArrowUp"] * 3 + ["ArrowRight"] * 5 + ["Enter"]:
        page.keyboard.press(key)
    assert builder_config(page)["environment"]["goals"][2] == [5.5, 3.5]
    page.keyboard.press("Enter")  # on a goal: removes it
    assert len(builder_config(page)["environment"]["goals"]) == 2
    # a trajectory through the obstacle: the refusal is beside that trajectory
    page.get_by_role("button", name="Add a trajectory").click()
    draw(page, "draws the selected path", [[5, 8]])
    settled(page)
    row = page.locator('#items [data-field="trajectories[1]"] .field-error')
    assert row.inner_text() == "path: segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0"
    # a file of trajectories is imported as the dashboard imports it, after the drawn ones
    page.get_by_role("button", name="Remove trajectory 2").click()
    settled(page)
    good = tmp_path / "left.csv"
    good.write_text("x,y\n5,0.5\n3.5,3\n2,9\n")
    page.get_by_label("Import trajectories").set_input_files([str(good)])
    wait_until(page, "document.getElementById('cell-status').textContent.startsWith('Imported')")
    assert builder_config(page)["trajectories"] == [{"label": "trajectory 1", "path": [[5, 0.5], [2, 9]]},
                                                    {"label": "left", "path": [[5, 0.5], [3.5, 3], [2, 9]]}]
    imported = builder_config(page)
    bad = tmp_path / "through.json"
    bad.write_text(json.dumps([[5, 0.5], [5, 8]]))
    page.get_by_label("Import trajectories").set_input_files([str(bad)])
    wait_until(page, "document.getElementById('import-errors').textContent.length > 0")
    assert page.locator("#import-errors li").all_inner_texts() == [
        "Not imported: trajectories[2].path: segment 1 ([5, 0.5] -> [5, 8]) crosses obstacle 0"]
    assert builder_config(page) == imported  # a refused file changes nothing
    page.context.close()
