"""The dashboard of a learned condition, in real chromium: guesses spent of the budget and
every model version with its fit, on desktop and phone, checked with axe-core."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from tests.browser_support import (
    DESKTOP,
    PHONE,
    PageErrors,
    create,
    needs_chromium,
    new_page,
    shot,
    start_server,
    wait_until,
)
from tests.factories import ADMIN, ADMIN_TOKEN, ROOT
from tests.servers import wait_for_runs

pytestmark = needs_chromium
STUDY = {
    "kind": "learning", "slug": "learned-dash", "environment": "env1", "episodes": 40, "seed": 2,
    "parameters": {"shaping": "cost"},
    "conditions": [{"observer": "human", "runs": 4, "strategy": "learned", "guess_budget": 24},
                   {"observer": "Q-OBS-P", "runs": 4}],
    "human_feedback": {"round_guesses": 12, "guesses_per_query": 3},
    "tasks_per_participant": 1000,
}  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "learned-dash")
    create(srv, STUDY)
    bots = subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", srv.base, "--study", "learned-dash",
         "--participants", "4", "--json", "--not-pilot", "--seed", "3"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bots.returncode == 0, bots.stderr
    wait_for_runs(srv, "learned-dash")
    yield srv
    srv.stop()


@pytest.mark.parametrize("viewport", ["desktop", "phone"])
def test_the_dashboard_shows_the_budget_and_every_model_version(server, browser, viewport):
    errors = PageErrors()
    page = new_page(browser, errors, **({"viewport": DESKTOP} if viewport == "desktop" else PHONE))
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.locator("#studies-body a", has_text="learned-dash").click()
    wait_until(page, "document.querySelectorAll('.learned-versions tbody tr').length > 0")
    progress = httpx.get(f"{server.base}/api/v1/admin/studies/learned-dash", headers=ADMIN, timeout=30).json()
    learned = next(c for c in progress["conditions"] if c.get("strategy") == "learned")
    summary = page.locator(".learned-summary").inner_text()
    assert "24 of 24 guesses" in summary and f"{len(learned['model_versions'])} model versions" in summary
    assert "(24 received, 0 awaited)" in summary
    rows = page.locator(".learned-versions tbody tr")
    assert rows.count() == len(learned["model_versions"]) >= 3
    first = rows.first.locator("td").all_inner_texts()
    assert first[:3] == ["0", "0", "fallback:Q-OBS-P"]
    last_version = learned["model_versions"][-1]
    last = rows.last.locator("td").all_inner_texts()
    assert last[1] == "24" and last[2] == last_version["family"]
    for name, value in last_version["parameters"].items():
        assert f"{name} {value:.3f}" in last[3]
    mean = last_version["mean_legibility"]  # None when no run of the version reached the target
    assert last[6] == ("–" if mean is None else f"{mean:.3f}")
    # λ against guesses: one point per version and series, in the condition's colour
    points = page.evaluate(
        """[...document.querySelectorAll('.learned-chart .series')].map((g) => ({
              series: g.dataset.series, stroke: g.querySelector('polyline').getAttribute('stroke'),
              n: g.querySelectorAll('circle').length }))"""
    )
    assert {p["series"] for p in points} == {"mean_legibility", "mean_model_legibility"}
    assert {p["stroke"] for p in points} == {learned["colour"]}
    assert max(p["n"] for p in points) == len(learned["model_versions"])
    # the episode chart leaves the learned condition out (its runs are retrained per version)
    assert page.locator("#curves .series[data-condition='human']").count() == 0
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "sideways scrolling"
    page.locator("#learned").scroll_into_view_if_needed()
    shot(page, f"45-learned-condition-{viewport}")
    assert not errors.errors, errors.errors
    page.context.close()
