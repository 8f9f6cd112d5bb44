"""Issue 9, items 1-3, in real chromium: the outbox keeps every answer a re-send can
still store, storage is per study and PROLIFIC_PID, and a second device does not cut
off the first. Each status-code path is injected into one request with page.route;
the two-device case uses two browser contexts against the real server."""

from __future__ import annotations

import json

import pytest

from tests.browser_support import (
    answer_task,
    create,
    join_and_start,
    needs_chromium,
    new_page,
    shot,
    start_server,
    storage,
    stored_responses,
    study_config,
    wait_until,
)

pytestmark = needs_chromium

FAST = {"animation_step_ms": 30, "practice": [], "questionnaire": [], "ask_confidence": False}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = start_server(tmp_path_factory, "outbox")
    create(srv, study_config("codes", srv.port, tasks_per_participant=4, episodes=30,
                             conditions=[{"observer": "human", "runs": 30}], **FAST))  # fmt: skip
    yield srv
    srv.stop()


#: The statuses these tests inject (and the real 410 of an expired lease), which chromium logs.
ALSO_EXPECTED = ("the server responded with a status of",)


class OneRefusal:
    """Answers the first POST of an answer with ``status`` (or a network failure), lets the
    rest through, and records every response_id sent and every join."""

    def __init__(self, page, status: int | None) -> None:
        self.status, self.sent, self.joins, self.injected = status, [], 0, False
        page.route("**/api/v1/participant/responses", self.on_response)
        page.route("**/api/v1/studies/*/participants", self.on_join)

    def on_response(self, route) -> None:
        self.sent.append(json.loads(route.request.post_data)["response_id"])
        if self.injected:
            route.continue_()
            return
        self.injected = True
        if self.status is None:
            route.abort("internetdisconnected")
            return
        body = {"error": f"injected_{self.status}", "message": f"injected {self.status}"}
        headers = {"Retry-After": "1"} if self.status == 429 else {}
        route.fulfill(status=self.status, json=body, headers=headers)

    def on_join(self, route) -> None:
        self.joins += 1
        route.continue_()


KEPT = [None, 401, 408, 429, 500, 502, 503]
DROPPED = [400, 403, 404, 409, 410, 413, 422]


@pytest.mark.parametrize("status", KEPT, ids=lambda s: "network" if s is None else str(s))
def test_an_answer_is_kept_and_resent_with_the_same_id(server, browser, errors, status):
    page = new_page(browser, errors)
    pid = f"kept-{status}"
    join_and_start(page, f"{server.base}/s/codes?PROLIFIC_PID={pid}&SESSION_ID=s-{status}")
    answer_task(page, confidence=None)  # one answer through, so the page is past its first join
    wait_until(page, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    page.evaluate("localStorage.setItem('another-site-key', 'kept')")
    refusal = OneRefusal(page, status)
    joins_before = refusal.joins
    answer_task(page, confidence=None)
    wait_until(page, "document.querySelector('#progress-text').textContent.startsWith('2 of')")
    assert storage(page, "codes", pid, "outbox") == []
    first = refusal.sent[0]
    assert refusal.sent.count(first) >= 2, "the refused answer was sent again"
    stored = [r for r in stored_responses(server) if r.response_id == first]
    assert len(stored) == 1  # kept, re-sent with the same response_id, stored once
    if status == 401:
        assert refusal.joins == joins_before + 1, "a 401 re-joins once with the same ids"
    assert not storage(page, "codes", pid, "refused")
    assert page.evaluate("localStorage.getItem('another-site-key')") == "kept"  # never cleared wholesale
    page.context.close()


@pytest.mark.parametrize("status", DROPPED)
def test_an_answer_refused_for_good_leaves_the_outbox_and_the_page_goes_on(server, browser, errors, status):
    page = new_page(browser, errors)
    pid = f"dropped-{status}"
    join_and_start(page, f"{server.base}/s/codes?PROLIFIC_PID={pid}")
    refusal = OneRefusal(page, status)
    answer_task(page, confidence=None)
    # the refused snippet is not answered: the page asks for the next task (its lease
    # is still running, so the server gives the same one back) and the participant goes on
    wait_until(page, "document.getElementById('notice').textContent.length > 0")
    assert storage(page, "codes", pid, "outbox") == []
    refused = storage(page, "codes", pid, "refused")
    assert [(r["response_id"], r["status"]) for r in refused] == [(refusal.sent[0], status)]
    assert not [r for r in stored_responses(server) if r.response_id == refusal.sent[0]]
    assert refusal.sent.count(refusal.sent[0]) == 1, "a refusal re-sending cannot fix is not re-sent"
    answer_task(page, confidence=None)
    wait_until(page, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    page.context.close()


def test_a_second_device_does_not_cut_off_the_first(server, browser, errors):
    """Device 1 answers offline; the same person opens the link on device 2; device 1
    comes back: its queued answer is stored (today's server rotates the token, so device 1
    gets 401, re-joins and re-sends; with per-device tokens it is simply accepted)."""
    url = f"{server.base}/s/codes?PROLIFIC_PID=two-devices&STUDY_ID=st&SESSION_ID=sess-1"
    one = new_page(browser, errors)
    two = new_page(browser, errors)
    join_and_start(one, url)
    answer_task(one, confidence=None)
    wait_until(one, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    one.wait_for_selector("#choices button:not([disabled])")
    one.context.set_offline(True)
    answer_task(one, confidence=None)
    wait_until(one, "document.getElementById('status').textContent.includes('Connection lost')")
    queued = storage(one, "codes", "two-devices", "outbox")
    assert len(queued) == 1

    two.goto(url)  # a new device knows nothing: consent, then the participation resumes
    two.get_by_role("button", name="I agree").click()
    two.wait_for_selector("#task:not([hidden])")
    assert "Welcome back" in two.locator("#notice").inner_text()
    shot(two, "20-second-device")

    one.context.set_offline(False)
    wait_until(one, "document.querySelector('#progress-text').textContent.startsWith('2 of')", timeout=40)
    assert storage(one, "codes", "two-devices", "outbox") == []
    assert [r.response_id for r in stored_responses(server) if r.response_id == queued[0]["response_id"]]
    # both devices keep working on the one participation; nobody is sent back to consent
    answer_task(two, confidence=None)
    wait_until(
        two,
        "['2 of', '3 of'].some((p) => document.querySelector('#progress-text').textContent.startsWith(p))",
    )
    answer_task(one, confidence=None)
    for page in (one, two):
        assert page.locator("#consent").is_hidden()
    ids = [r.response_id for r in stored_responses(server)]
    assert len(ids) == len(set(ids))
    assert not storage(one, "codes", "two-devices", "refused")
    one.context.close()
    two.context.close()


def test_a_shared_browser_keeps_each_participant_apart(server, browser, errors):
    page = new_page(browser, errors)
    page.goto(f"{server.base}/api/v1/health")
    page.evaluate("localStorage.setItem('another-site-key', 'kept')")
    join_and_start(page, f"{server.base}/s/codes?PROLIFIC_PID=person-a")
    answer_task(page, confidence=None)
    wait_until(page, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    token_a = storage(page, "codes", "person-a", "token")

    page.goto(f"{server.base}/s/codes?PROLIFIC_PID=person-b")  # another person, same browser
    page.wait_for_selector("#consent:not([hidden])")  # consent first, not A's task
    shot(page, "21-shared-browser-consent")
    page.get_by_role("button", name="I agree").click()
    page.get_by_role("button", name="Start").click()
    page.wait_for_selector("#task:not([hidden])")
    token_b = storage(page, "codes", "person-b", "token")
    assert token_b and token_b != token_a
    assert storage(page, "codes", "person-a", "token") == token_a  # A's storage untouched

    page.goto(f"{server.base}/s/codes?PROLIFIC_PID=person-a")  # A again: resumes, no consent
    page.wait_for_selector("#task:not([hidden])")
    assert page.locator("#consent").is_hidden()
    page.once("dialog", lambda dialog: dialog.accept())
    page.get_by_role("button", name="Withdraw from the study").click()
    page.wait_for_selector("#withdrawn:not([hidden])")
    # nothing is cleared wholesale: B's participation and other sites' keys remain
    assert storage(page, "codes", "person-b", "token") == token_b
    assert page.evaluate("localStorage.getItem('another-site-key')") == "kept"
    page.context.close()


def test_without_an_external_id_a_lost_token_keeps_the_answer_and_says_so(server, browser, errors):
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/codes")
    refusal = OneRefusal(page, 401)
    answer_task(page, confidence=None)
    page.wait_for_selector("#error:not([hidden])")
    assert "session has ended" in page.locator("#error-text").inner_text()
    assert len(storage(page, "codes", None, "outbox")) == 1  # kept, not silently dropped
    assert refusal.joins == 0  # nothing to prove who it is: no anonymous re-join
    page.context.close()


def test_a_real_410_from_the_server_drops_the_answer_and_the_page_goes_on(server, browser, errors):
    """Not injected: the lease runs out while the participant thinks, the server refuses
    the late answer (410 task_expired), and the participant gets the next snippet."""
    create(server, study_config("expiry", server.port, tasks_per_participant=2, episodes=30,
                                conditions=[{"observer": "human", "runs": 4}],
                                human_feedback={"judged_episodes": [0, 1], "lease_seconds": 1.5}, **FAST))  # fmt: skip
    page = new_page(browser, errors)
    join_and_start(page, f"{server.base}/s/expiry?PROLIFIC_PID=slow-thinker")
    page.wait_for_selector("#choices button:not([disabled])")
    page.wait_for_timeout(2000)
    answer_task(page, confidence=None)
    wait_until(page, "document.getElementById('notice').textContent.includes('ran out')")
    refused = storage(page, "expiry", "slow-thinker", "refused")
    assert [(r["status"], r["error"]) for r in refused] == [(410, "task_expired")]
    answer_task(page, confidence=None)
    wait_until(page, "document.querySelector('#progress-text').textContent.startsWith('1 of')")
    page.context.close()


def test_answers_queued_by_the_older_page_are_sent_after_an_upgrade(server, browser, errors):
    """The page before this one kept one outbox per study (legibility:<study>:outbox)."""
    import httpx

    joined = httpx.post(f"{server.base}/api/v1/studies/codes/participants",
                        json={"consent": True, "PROLIFIC_PID": "legacy"}, timeout=30).json()  # fmt: skip
    auth = {"Authorization": f"Bearer {joined['token']}"}
    task = httpx.get(f"{server.base}/api/v1/participant/task", headers=auth, timeout=30).json()["task"]
    item = {"response_id": "legacy0000000001", "task_id": task["id"], "goal": 0}
    page = new_page(browser, errors)
    page.goto(f"{server.base}/api/v1/health")
    page.evaluate(f"""() => {{ localStorage.setItem('legibility:codes:token', {joined["token"]!r});
                              localStorage.setItem('legibility:codes:outbox', {json.dumps([item])!r}); }}""")
    page.goto(f"{server.base}/s/codes?PROLIFIC_PID=someone-else")
    page.wait_for_selector("#consent:not([hidden])")  # the old token is not taken over
    wait_until(page, "localStorage.getItem('legibility:codes:outbox') === null")
    assert [r.response_id for r in stored_responses(server) if r.response_id == item["response_id"]]
    assert page.evaluate("localStorage.getItem('legibility:codes:token')") is None
    page.context.close()
