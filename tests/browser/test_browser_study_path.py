"""A new researcher's whole path in real chromium, without typing JSON: sign in on the dashboard,
draw a judgement study in the builder (a grid, two goals, a trajectory, an attention check), fill
its texts from the template, save it as a draft, preview it as a pilot participant, launch it,
let `legibility bots --not-pilot` answer, see their guesses on the dashboard and export them
(the pilot left out)."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
import sys
import zipfile

import pytest

from tests.browser_support import (
    DOCS_SHOTS,
    SHOTS,
    admin_get,
    click_cell,
    empty_grid,
    needs_chromium,
    new_page,
    settled,
    start_server,
    wait_until,
)
from tests.factories import ADMIN_TOKEN, ROOT

pytestmark = needs_chromium
SLUG = "first-study"
BOTS = 4
#: From the start [4, 2] of a 5x5 grid up the middle, then right to the target at the top right.
TRAJECTORY = [[3, 2], [2, 2], [1, 2], [1, 3], [0, 3], [0, 4]]
#: An attention check heading for the other goal, at the top left.
CHECK = [[3, 2], [2, 2], [2, 1], [1, 1], [1, 0], [0, 0]]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "study-path")
    yield srv
    srv.stop()







def pilot_rows(server) -> dict:
    return admin_get(server, f"/studies/{SLUG}/export", format="json", include_pilot="true").json()


def preview_as_a_pilot(page, server, errors, *, shoot: bool = False) -> str:
    """Preview in the builder, open the link (a new tab), consent and answer one task; the pilot's id."""
    page.get_by_role("button", name="Preview").click()
    with page.context.expect_page() as opened:
        page.get_by_role("link", name="Open the preview").click()
    participant = opened.value
    errors.watch(participant)
    participant.wait_for_selector("#consent:not([hidden])")
    assert participant.get_by_role("button", name="I agree").is_visible()
    if shoot:
        SHOTS.mkdir(parents=True, exist_ok=True)
        participant.set_viewport_size({"width": 1000, "height": 420})
        participant.screenshot(path=str(SHOTS / "preview.png"))
        if DOCS_SHOTS:
            shutil.copy(SHOTS / "preview.png", ROOT / "docs" / "img" / "preview.png")
    participant.get_by_role("button", name="I agree").click()
    participant.get_by_role("button", name="Start").click()
    participant.wait_for_selector("#task:not([hidden])")
    participant.locator("#choices button:not([disabled])").first.click(timeout=30_000)
    if participant.locator("#confidence:not([hidden])").count():
        participant.locator("#confidence-buttons button").nth(4).click()
    rows = pilot_rows(server)
    assert len(rows["participants"]) == 1 and rows["participants"][0]["pilot"] is True, rows["participants"]
    pilot = rows["participants"][0]["participant"]
    wait_until(participant, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    assert any(r["participant"] == pilot for r in pilot_rows(server)["responses"])
    participant.close()
    page.bring_to_front()
    return pilot


def test_a_researcher_draws_previews_launches_and_exports_a_study(server, browser, errors):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    # the dashboard, then its link to the builder (the token is the tab's)
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.get_by_role("link", name="study builder").click()
    page.wait_for_selector("#grid-section:not([hidden])")
    wait_until(page, "document.querySelectorAll('#grid .cell-hit').length > 0")

    # draw: a 5x5 grid, the target at the top right, another goal at the top left
    page.get_by_label("Slug").fill(SLUG)
    empty_grid(page, 5, 5)
    click_cell(page, 0, 4)
    click_cell(page, 0, 0)
    page.get_by_label("makes a goal the target").check()
    click_cell(page, 0, 4)
    page.get_by_role("button", name="Add a trajectory").click()
    for row, col in TRAJECTORY:
        click_cell(page, row, col)
    page.get_by_role("button", name="Add an attention check").click()
    for row, col in CHECK:
        click_cell(page, row, col)
    page.get_by_label("The right answer of attention check 1").select_option(label="answer: goal 2")
    page.get_by_role("button", name="Fill the texts from the template").click()
    settled(page)
    assert page.locator("#config-errors li").all_inner_texts() == []
    assert "accepts" in page.locator("#config-ok").inner_text()

    # save: a draft
    page.get_by_role("button", name="Save as a draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    study = admin_get(server, f"/studies/{SLUG}").json()
    assert study["status"] == "draft", study
    assert study["links"]["participant"] == f"{server.base}/s/{SLUG}"
    stored = admin_get(server, f"/studies/{SLUG}/config").json()
    assert stored["environment"]["goals"] == [[0, 4], [0, 0]] and stored["environment"]["target"] == 0
    assert stored["trajectories"][0]["path"] == [[4, 2], *TRAJECTORY]
    assert stored["attention_checks"]["items"][0] == {"path": [[4, 2], *CHECK], "goal": 1}

    # preview: the participant page in a new tab, as a pilot
    first = preview_as_a_pilot(page, server, errors, shoot=True)
    # the dashboard shows the draft its own buttons; Edit in the builder opens it again
    page.get_by_role("link", name="Dashboard").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.locator("#studies-body a", has_text=SLUG).click()
    page.wait_for_selector("#study:not([hidden])")
    wait_until(page, "!document.getElementById('launch').hidden")
    assert page.locator("#preview").is_visible() and page.locator("#pause").is_hidden()
    page.get_by_role("link", name="Edit in the builder").click()
    page.wait_for_selector("#grid-section:not([hidden])")
    wait_until(page, "document.getElementById('slug').value === 'first-study'")
    wait_until(page, "!document.getElementById('launch').hidden")
    # after the pilot, a text changed and saved again: still a draft, the pilot gone with the old design
    page.get_by_label("Title").fill("Where is the robot going? (v2)")
    settled(page)
    page.get_by_role("button", name="Save the draft").click()
    wait_until(page, "document.getElementById('saved').textContent.startsWith('Saved')")
    assert admin_get(server, f"/studies/{SLUG}").json()["status"] == "draft"
    assert admin_get(server, f"/studies/{SLUG}/config").json()["title"] == "Where is the robot going? (v2)"
    assert all(p["participant"] != first for p in pilot_rows(server)["participants"])
    pilot_id = preview_as_a_pilot(page, server, errors)

    # launch
    page.get_by_role("button", name="Launch").click()
    wait_until(page, "document.getElementById('saved').textContent.includes('active')")
    assert admin_get(server, f"/studies/{SLUG}").json()["status"] == "active"
    assert page.get_by_role("button", name="Launch").is_hidden()

    # the dashboard: Pause, not Launch
    page.get_by_role("link", name="Dashboard").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.locator("#studies-body a", has_text=SLUG).click()
    page.wait_for_selector("#study:not([hidden])")
    wait_until(page, "!document.getElementById('pause').hidden")
    assert page.locator("#launch").is_hidden() and page.locator("#preview").is_hidden()

    # bots answer as ordinary participants
    bots = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", server.base, "--study", SLUG,
         "--participants", str(BOTS), "--not-pilot", "--seed", "3", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert bots.returncode == 0, bots.stderr
    answered = json.loads(bots.stdout)
    judgement = admin_get(server, f"/studies/{SLUG}/judgement").json()
    guesses = sum(x["guesses"] for t in judgement["trajectories"] for x in t["prefixes"])
    assert guesses > 0, (answered, judgement)
    # the dashboard's judgement panel shows them (it refreshes every 3 s)
    page.wait_for_selector("#judgement-panel:not([hidden])")
    for x in (x for t in judgement["trajectories"] for x in t["prefixes"] if x["guesses"]):
        shown = f"({x['target_guesses']} of {x['guesses']})"
        wait_until(
            page, f"document.getElementById('prefixes-body').textContent.includes({shown!r})", timeout=15
        )

    # the export: the bots' answers in, the pilot out
    exported = admin_get(server, f"/studies/{SLUG}/export", format="json").json()
    ids = {p["participant"] for p in exported["participants"]}
    assert pilot_id not in ids and len(ids) == BOTS, exported["participants"]
    assert all(p["pilot"] is False for p in exported["participants"])
    judged = [r for r in exported["responses"] if r["participant"] in ids]
    assert judged and {r["participant"] for r in exported["responses"]} == ids
    # the dashboard's download: the same participants and answers
    with page.expect_download() as download:
        page.get_by_role("button", name="Download export (zip)").click()
    assert download.value.suggested_filename == f"{SLUG}-export.zip"
    with zipfile.ZipFile(download.value.path()) as archive:
        participants = list(csv.DictReader(io.StringIO(archive.read("participants.csv").decode())))
        responses = list(csv.DictReader(io.StringIO(archive.read("responses.csv").decode())))
    assert {p["participant"] for p in participants} == ids and pilot_id not in {
        p["participant"] for p in participants
    }
    assert len(responses) == len(exported["responses"])
    page.context.close()
