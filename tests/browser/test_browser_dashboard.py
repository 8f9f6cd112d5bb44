"""Issue 14, dashboard, in real chromium: the learning-curve chart, the trajectory shown
where the user clicked, one labelled definition of each participant count, and no
sideways scrolling on a phone; every screen screenshotted and checked with axe-core."""

from __future__ import annotations

import httpx
import pytest

from legibility.colours import CONDITION_COLOURS
from tests.browser_support import (
    DESKTOP,
    PHONE,
    create,
    needs_chromium,
    new_page,
    shot,
    sign_in_to_dashboard,
    start_server,
    study_config,
    wait_until,
)
from tests.factories import ADMIN
from tests.servers import wait_for_runs

pytestmark = needs_chromium
CONDITIONS = [
    {"observer": "human", "runs": 2},
    {"observer": "Q-OBS-P", "runs": 20},
    {"observer": "Q-L", "runs": 20},
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "dashboard")
    create(srv, study_config("many-runs", srv.port, episodes=60, conditions=CONDITIONS))
    join = f"{srv.base}/api/v1/studies/many-runs/participants"
    for body in (
        {"consent": True, "PROLIFIC_PID": "p1"},
        {"consent": True, "PROLIFIC_PID": "p2"},
        {"consent": False},
    ):
        assert httpx.post(join, json=body, timeout=30).status_code == 200
    wait_for_runs(srv, "many-runs", humans=False)  # the simulated conditions train in the background
    yield srv
    srv.stop()




def open_study(page, slug: str) -> None:
    page.locator("#studies-body a", has_text=slug).click()
    page.wait_for_selector("#study:not([hidden])")
    wait_until(page, "document.querySelectorAll('#runs-body tr').length > 0")


@pytest.mark.parametrize("viewport", ["desktop", "phone"])
def test_one_labelled_definition_of_each_participant_count(server, browser, errors, viewport):
    page = new_page(browser, errors, **({"viewport": DESKTOP} if viewport == "desktop" else PHONE))
    sign_in_to_dashboard(page, server)
    headers = page.locator("#studies thead th").all_inner_texts()
    row = page.locator("#studies-body tr", has_text="many-runs").locator("td").all_inner_texts()
    joined = headers.index("Joined (consented)")
    declined = headers.index("Declined consent")
    assert (row[joined].split()[-1], row[declined].split()[-1]) == ("2", "1")
    shot(page, f"40-studies-{viewport}")
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "sideways scrolling"
    open_study(page, "many-runs")
    counts = dict(zip(page.locator("#participants dt").all_inner_texts(),
                      page.locator("#participants dd").all_inner_texts(), strict=True))  # fmt: skip
    assert (
        counts["Joined (consented)"] == "2" and counts["Declined consent"] == "1" and counts["active"] == "2"
    )
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "sideways scrolling"
    shot(page, f"41-study-{viewport}")
    page.context.close()


def test_the_learning_curves_have_axes_n_and_the_conditions_colours(server, browser, errors):
    page = new_page(browser, errors)
    sign_in_to_dashboard(page, server)
    open_study(page, "many-runs")
    wait_until(page, "document.querySelectorAll('#curves .series').length === 3")
    texts = page.evaluate("[...document.querySelectorAll('#curves text')].map((t) => t.textContent)")
    assert {"episode", "mean greedy λ", "n"} <= set(texts)
    assert {"0.00", "1.00"} <= set(texts)
    series = page.evaluate(
        """() => [...document.querySelectorAll('#curves .series')].map((g) => ({
              condition: g.dataset.condition, stroke: g.querySelector('polyline').getAttribute('stroke'),
              titles: [...g.querySelectorAll('title')].map((t) => t.textContent) }))"""
    )
    assert {s["condition"]: s["stroke"] for s in series} == {
        name: CONDITION_COLOURS[name] for name in ("human", "Q-OBS-P", "Q-L")
    }  # the colours of legibility.colours, the same as the figures'
    progress = httpx.get(f"{server.base}/api/v1/admin/studies/many-runs", headers=ADMIN, timeout=30).json()
    qobsp = next(c for c in progress["conditions"] if c["condition"] == "Q-OBS-P")
    # each point is the mean over the runs whose greedy rollout reached the target, n of them
    curves = [r["learning_curve"] for r in progress["runs"] if r["condition"] == "Q-OBS-P"]
    for point in qobsp["learning_curve"]:
        values = [c[point["episode"]] for c in curves if c[point["episode"]] is not None]
        assert point["n"] == len(values) and point["mean"] == pytest.approx(sum(values) / len(values))
    assert {e for e in range(len(curves[0])) if any(c[e] is not None for c in curves)} == {
        p["episode"] for p in qobsp["learning_curve"]
    }
    titles = next(s["titles"] for s in series if s["condition"] == "Q-OBS-P")
    assert len(titles) == len(qobsp["learning_curve"]) > 0
    for point, title in zip(qobsp["learning_curve"], titles, strict=True):
        assert f"episode {point['episode']}: mean λ {point['mean']:.3f}, n = {point['n']} of 20 runs" in title
    # one line width whatever the slope: strokes do not scale with the drawing
    widths = page.evaluate(
        "[...document.querySelectorAll('#curves .curve-line')].map((l) => getComputedStyle(l).vectorEffect)"
    )
    assert set(widths) == {"non-scaling-stroke"}
    legend = page.locator("#curve-legend").inner_text()
    assert "Q-OBS-P" in legend and "n = " in legend
    shot(page, "42-curves")
    page.context.close()


@pytest.mark.parametrize("viewport", ["desktop", "phone"])
def test_a_runs_trajectory_is_drawn_under_its_row(server, browser, errors, viewport):
    page = new_page(browser, errors, **({"viewport": DESKTOP} if viewport == "desktop" else PHONE))
    sign_in_to_dashboard(page, server)
    open_study(page, "many-runs")
    last = page.locator("#runs-body tr").last
    last.scroll_into_view_if_needed()
    last.get_by_role("button").click()
    wait_until(page, "document.getElementById('run-caption').textContent.includes('greedy trajectory')")
    where = page.evaluate(
        """() => { const fig = document.getElementById('run-figure').getBoundingClientRect();
                   const detail = document.querySelector('#runs-body tr.run-detail');
                   return { top: fig.top, bottom: fig.bottom, height: window.innerHeight,
                            after: detail && detail.previousElementSibling.dataset.run,
                            last: [...document.querySelectorAll('#runs-body tr[data-run]')].pop().dataset.run }; }"""
    )
    assert where["after"] == where["last"], "the figure sits right under the clicked run"
    assert where["top"] >= 0 and where["top"] < where["height"], (
        "the figure is on screen where the user clicked"
    )
    assert page.locator("#run-grid polyline").get_attribute("points")
    wait_until(
        page, "document.querySelector('#runs-body tr.run-detail') !== null"
    )  # survives the 3 s refresh
    page.wait_for_timeout(3500)
    assert page.locator("#runs-body tr.run-detail #run-figure").count() == 1
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "sideways scrolling"
    shot(page, f"43-run-trajectory-{viewport}", full_page=False)
    page.context.close()
