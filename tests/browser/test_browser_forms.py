"""The dashboard names each condition's integration form and policy shaping's C, in real
chromium: the conditions table against the progress JSON, with people's guesses in."""

from __future__ import annotations

import uuid

import httpx
import pytest

from tests.browser_support import (
    create,
    needs_chromium,
    new_page,
    shot,
    start_server,
    study_config,
    wait_until,
)
from tests.factories import ADMIN, ADMIN_TOKEN

pytestmark = needs_chromium
CONDITIONS = [
    {"observer": "human", "runs": 1, "shaping": "policy"},
    {"observer": "Q-OBS-P", "runs": 1},
    {"name": "paper P", "observer": "Q-OBS-P", "runs": 1, "shaping": "paper"},
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "forms")
    create(srv, study_config("forms", srv.port, conditions=CONDITIONS, practice=[],
                             parameters={"consistency": 0.75}))  # fmt: skip
    # one participant answers two snippets (the target both times), so C has guesses to estimate from
    joined = httpx.post(f"{srv.base}/api/v1/studies/forms/participants", json={"consent": True, "PROLIFIC_PID": "p"},
                        timeout=30).json()  # fmt: skip
    headers = {"Authorization": f"Bearer {joined['token']}"}
    for _ in range(2):
        task = httpx.get(f"{srv.base}/api/v1/participant/task", headers=headers, timeout=30).json()
        assert task["status"] == "task", task
        goal = next(g["index"] for g in task["task"]["goals"] if g["cell"] == [2, 7])
        body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": goal, "confidence": 3}
        assert httpx.post(f"{srv.base}/api/v1/participant/responses", json=body, headers=headers,
                          timeout=30).status_code == 200  # fmt: skip
    yield srv
    srv.stop()


def test_the_conditions_table_names_each_form_and_c(server, browser, errors):
    progress = httpx.get(f"{server.base}/api/v1/admin/studies/forms", headers=ADMIN, timeout=30).json()
    by_name = {c["condition"]: c for c in progress["conditions"]}
    human = by_name["human"]
    assert human["shaping"] == "policy" and human["consistency"] == 0.75 and human["consistency_guesses"] >= 1
    page = new_page(browser, errors)
    page.goto(f"{server.base}/admin")
    page.get_by_label("Admin token").fill(ADMIN_TOKEN)
    page.get_by_role("button", name="Sign in").click()
    page.locator("#studies-body a", has_text="forms").click()
    wait_until(page, "document.querySelectorAll('#conditions-body tr').length === 3")
    headers = page.locator("#conditions-body").locator("xpath=..").locator("thead th").all_inner_texts()
    form, c = headers.index("Form"), headers.index("C (set / from guesses)")
    rows = {}
    for tr in page.locator("#conditions-body tr").all():
        cells = [t.split("\n")[-1].strip() for t in tr.locator("td").all_inner_texts()]
        rows[cells[0].split(" (")[0]] = (cells[form], cells[c])
    estimate = f"{human['estimated_consistency']:.2f} ({human['consistency_guesses']} guesses)"
    assert rows == {
        "human": ("policy", f"0.75 / {estimate}"),
        "Q-OBS-P": ("policy", "0.75"),  # no form named: a simulated observer's best measured, with the study's C
        "paper P": ("paper", "–"),
    }
    shot(page, "90-condition-forms")
    page.context.close()
