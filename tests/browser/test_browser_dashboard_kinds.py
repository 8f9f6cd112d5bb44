"""Each kind of study its own dashboard, in real chromium: a judgement study answered by
`legibility bots` shows its guesses per trajectory and prefix (the stored answers' counts),
people's P(g* | prefix) beside the model's, the quota and the links, and no learning
curves, conditions or runs; a learning study keeps its panels; Pause shows only while a
study is active and Resume only while it is paused."""

from __future__ import annotations

import shutil

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.browser_support import (
    DOCS_IMG,
    DOCS_SHOTS,
    SHOTS,
    create,
    needs_chromium,
    new_page,
    shot,
    start_server,
    study_config,
    wait_until,
)
from tests.factories import ADMIN, ADMIN_TOKEN, run_cli
from tests.servers import wait_for_runs

pytestmark = needs_chromium
TRAJECTORIES = [
    {"label": "right early", "path": [[8, 4], [8, 5], [8, 6], [8, 7], [7, 7], [6, 7], [5, 7], [4, 7], [3, 7], [2, 7]]},
    {"label": "up the middle", "path": [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]},
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "dashboard-kinds")
    create(srv, {"kind": "judgement", "slug": "judge-dash", "environment": "env1", "trajectories": TRAJECTORIES,
                 "prefix_fractions": [0.25, 0.5, 0.75], "participant_quota": 12, "tasks_per_participant": 2})  # fmt: skip
    run_cli("bots", "--url", srv.base, "--study", "judge-dash", "--participants", "5", "--seed", "3", "--json", "--not-pilot")
    conditions = [{"observer": "human", "runs": 1}, {"observer": "Q-OBS-P", "runs": 4}, {"observer": "Q-L", "runs": 4}]
    create(srv, study_config("learn-dash", srv.port, episodes=20, conditions=conditions))
    wait_for_runs(srv, "learn-dash", humans=False)  # the simulated conditions train in the background: a curve to show
    yield srv
    srv.stop()




def sign_in_and_open(page, server, slug: str) -> None:
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_selector("#studies:not([hidden])")
    page.locator("#studies-body a", has_text=slug).click()
    page.wait_for_selector("#study:not([hidden])")


def stored_counts(server) -> dict[tuple[int, int], tuple[int, int]]:
    """(trajectory, prefix steps) -> (guesses, naming the target), from the stored answers."""
    engine = create_engine(server.url)
    with engine.connect() as conn:
        rows = conn.execute(text(
            "SELECT s.position, s.step, count(*), sum(CASE WHEN r.correct THEN 1 ELSE 0 END) FROM responses r "
            "JOIN snippets s ON s.id = r.snippet_id JOIN studies st ON st.id = s.study_id "
            "WHERE st.slug = 'judge-dash' AND r.kind = 'judgement' GROUP BY s.position, s.step"
        )).all()  # fmt: skip
    engine.dispose()
    return {(position, step): (n, hits) for position, step, n, hits in rows}


def section_shot(page, last: str, name: str) -> None:
    """The study's panels from its heading down to ``last`` (the docs' picture, kept small)."""
    page.evaluate("window.scrollTo(0, 0)")
    top = page.locator("#study").bounding_box()
    bottom = page.locator(last).bounding_box()
    clip = {"x": top["x"], "y": top["y"], "width": top["width"], "height": bottom["y"] + bottom["height"] - top["y"] + 12}
    page.screenshot(path=str(SHOTS / name), clip=clip, full_page=True)


def visible(page, selector: str) -> bool:
    return page.locator(selector).is_visible()


def test_a_judgement_study_shows_its_guesses_per_trajectory_and_prefix(server, browser, errors):
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    sign_in_and_open(page, server, "judge-dash")
    wait_until(page, "document.querySelectorAll('#prefixes-body tr').length === 6")
    counts = stored_counts(server)
    assert sum(n for n, _ in counts.values()) == 10  # 5 bots x 2 trajectories
    panel = httpx.get(f"{server.base}/api/v1/admin/studies/judge-dash/judgement", headers=ADMIN, timeout=30).json()
    rows = page.locator("#prefixes-body tr")
    for i in range(rows.count()):
        row = rows.nth(i)
        key = (int(row.get_attribute("data-trajectory")), int(row.get_attribute("data-prefix")))
        cells = row.locator("td").all_inner_texts()
        n, hits = counts.get(key, (0, 0))
        assert cells[2].startswith(f"{n} of {panel['guesses_target']}"), (key, cells)
        assert cells[3] == (f"{hits / n:.2f} ({hits} of {n})" if n else "–"), (key, cells)
        prefix = next(p for t in panel["trajectories"] if t["position"] == key[0] for p in t["prefixes"]
                      if p["prefix_length"] == key[1])  # fmt: skip
        assert cells[4] == f"{prefix['model_p_target']:.2f}"
    assert panel["guesses_target"] == 4  # 12 people x 2 tasks over 6 prefixes
    assert "5 of 12 joined, 5 completed" in page.locator("#quota-label").inner_text()
    assert page.locator("#quota-bar").get_attribute("max") == "12"
    assert page.locator("#trajectories-body tr").count() == 2
    # a judgement study has no learning curves, conditions or runs; one of Pause and Resume
    for selector in ("#curves-panel", "#conditions-panel", "#runs-panel", "#snippets-line", "#resume", "#launch",
                     "#preview", "#edit-draft"):
        assert not visible(page, selector), selector
    assert visible(page, "#pause") and visible(page, "#judgement-panel") and visible(page, "#quota-panel")
    links = page.locator("#study-links").inner_text()
    assert f"{server.base}/s/judge-dash" in links and "PROLIFIC_PID={{%PROLIFIC_PID%}}" in links
    page.get_by_role("button", name="Pause").click()
    wait_until(page, "!document.getElementById('resume').hidden")
    assert not visible(page, "#pause")
    page.get_by_role("button", name="Resume").click()
    wait_until(page, "!document.getElementById('pause').hidden")
    assert not visible(page, "#resume")
    shot(page, "62-dashboard-judgement")
    section_shot(page, "#judgement-panel", "dashboard-judgement.png")
    if DOCS_SHOTS:
        shutil.copy(SHOTS / "dashboard-judgement.png", DOCS_IMG / "dashboard-judgement.png")
    page.context.close()


def test_a_learning_study_keeps_its_panels(server, browser, errors):
    httpx.post(f"{server.base}/api/v1/admin/studies/learn-dash/pause", headers=ADMIN, timeout=30)
    page = new_page(browser, errors, viewport={"width": 1280, "height": 900})
    sign_in_and_open(page, server, "learn-dash")
    wait_until(page, "document.querySelectorAll('#runs-body tr').length === 9")
    for selector in ("#curves-panel", "#conditions-panel", "#runs-panel", "#snippets-line", "#resume"):
        assert visible(page, selector), selector
    for selector in ("#judgement-panel", "#quota-panel", "#pause", "#preview", "#launch"):
        assert not visible(page, selector), selector
    page.get_by_role("button", name="Resume").click()
    wait_until(page, "!document.getElementById('pause').hidden")
    assert not visible(page, "#resume")
    wait_until(page, "document.querySelectorAll('#curves .series').length === 3")
    shot(page, "63-dashboard-learning")
    section_shot(page, "#runs-panel", "dashboard-learning.png")
    if DOCS_SHOTS:
        shutil.copy(SHOTS / "dashboard-learning.png", DOCS_IMG / "dashboard-learning.png")
    # back to the list, then the judgement study again: its own panels, not the learning study's
    page.get_by_role("button", name="All studies").click()
    page.locator("#studies-body a", has_text="judge-dash").click()
    wait_until(page, "document.querySelectorAll('#prefixes-body tr').length === 6")
    assert not visible(page, "#runs-panel")
    page.context.close()
