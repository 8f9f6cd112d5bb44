"""``shown_goals`` and prefixes are not confounded: each trajectory's prefixes are balanced
within each set of goals (participants given the sets in turn), on a grid and on a plane, as
participants meet it over HTTP against a live server; without ``shown_goals`` the balance is
over everyone, as before. The judgement panel puts people's share beside the model's P of the
sets those answers came from."""

from __future__ import annotations

import json
import uuid
from collections import Counter
from collections.abc import Iterator
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest

from legibility.inference import sampled_legibility
from legibility.workspace import cached_workspace, shown_target_probability
from tests.factories import ADMIN, ROOT
from tests.servers import Server, free_port

STUDIES = "/api/v1/admin/studies"
TASK = "/api/v1/participant/task"
#: env1's paths to its target (2, 7); env2 is env1 with a third goal, (0, 4).
GRID_PATHS = [
    [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]],
    [[8, 4], [8, 5], [8, 6], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
    [[8, 4], [7, 4], [7, 5], [7, 6], [6, 6], [5, 6], [4, 6], [3, 6], [2, 6], [2, 7]],
]
PLANE = json.loads((ROOT / "server/studies/templates/env5_plane_judgement.json").read_text())
FRACTIONS = [0.3, 0.6]


@pytest.fixture(scope="module")
def http(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    server = Server(f"sqlite:///{tmp_path_factory.mktemp('set-balance') / 'study.sqlite'}", free_port())
    server.start()
    with httpx.Client(base_url=server.base, timeout=60) as client:
        yield client
    server.stop()


def grid_study(trajectories: int, **overrides: Any) -> dict[str, Any]:
    return {
        "kind": "judgement", "slug": f"grid-{uuid.uuid4().hex[:8]}", "environment": "env2", "mode": "prefix",
        "trajectories": [{"label": f"t{i}", "path": p} for i, p in enumerate(GRID_PATHS[:trajectories])],
        "prefix_fractions": FRACTIONS, "tasks_per_participant": trajectories, **overrides,
    }  # fmt: skip


def plane_study(trajectories: int, **overrides: Any) -> dict[str, Any]:
    return {**PLANE, "slug": f"plane-{uuid.uuid4().hex[:8]}", "mode": "prefix", "ask_confidence": False,
            "trajectories": PLANE["trajectories"][:trajectories], "prefix_fractions": FRACTIONS,
            "tasks_per_participant": trajectories, **overrides}  # fmt: skip


def take_part(http: httpx.Client, slug: str, *, answer: int = 0, pilot: bool = False) -> int:
    """One participant joins (``pilot``: through a preview link) and answers every task
    (displayed goal ``answer``); their task count."""
    body: dict[str, Any] = {"consent": True, "PROLIFIC_PID": uuid.uuid4().hex}
    if pilot:
        link = http.post(f"{STUDIES}/{slug}/preview", headers=ADMIN)
        assert link.status_code == 200, link.text
        body |= {k: v[0] for k, v in parse_qs(urlsplit(link.json()["url"]).query).items()}
    joined = http.post(f"/api/v1/studies/{slug}/participants", json=body)
    assert joined.status_code == 200, joined.text
    headers = {"Authorization": f"Bearer {joined.json()['token']}"}
    done = 0
    while (task := http.get(TASK, headers=headers).json())["status"] == "task":
        body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": answer}
        assert http.post("/api/v1/participant/responses", json=body, headers=headers).status_code == 200
        done += 1
    return done


def cells_of(http: httpx.Client, slug: str, *, pilots: bool | None = False) -> Counter[tuple[str, int, float]]:
    """How many participants answered each (set of goals shown, trajectory, prefix), from the
    export: of the real participants, of the ``pilots`` (True), or of everyone (None)."""
    params = {"format": "json", "include_pilot": "true"}
    tables = http.get(f"{STUDIES}/{slug}/export", headers=ADMIN, params=params).json()
    shown = {p["participant"]: p["shown_goals"] for p in tables["participants"] if pilots in (None, p["pilot"])}
    return Counter((shown[r["participant"]], r["trajectory"], round(r["fraction_shown"], 6))
                   for r in tables["judgements"] if r["participant"] in shown)  # fmt: skip


@pytest.mark.parametrize("trajectories", [1, 2, 3])
@pytest.mark.parametrize("make", [grid_study, plane_study], ids=["grid", "plane"])
def test_every_set_sees_every_prefix_of_every_trajectory_alike(http, make, trajectories):
    config = make(trajectories, shown_goals=[[0, 1], [0, 1, 2]])
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    for _ in range(8):  # joining in turn: the sets alternate
        assert take_part(http, config["slug"]) == trajectories
    cells = cells_of(http, config["slug"])
    sets = {s for s, _, _ in cells}
    fractions = {f for _, _, f in cells}
    assert len(sets) == 2 and len(fractions) == 2
    for goals in sets:
        for trajectory in range(trajectories):
            counts = [cells[(goals, trajectory, f)] for f in fractions]
            # 4 participants of the set over 2 prefixes: 2 each (+-1 at most)
            assert sum(counts) == 4 and max(counts) - min(counts) <= 1, (goals, trajectory, cells)


def test_pilots_are_balanced_apart_from_the_real_participants(http):
    """Pilots (preview links) get the sets in turn among themselves, and their prefixes are
    balanced among the pilots of their set: the real participants' balance is theirs alone."""
    config = grid_study(1, shown_goals=[[0, 1], [0, 1, 2]])
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    for _ in range(4):  # a pilot, then a real participant, in turn
        assert take_part(http, config["slug"], pilot=True) == 1
        assert take_part(http, config["slug"]) == 1
    for pilots in (True, False):
        cells = cells_of(http, config["slug"], pilots=pilots)
        # each of the 2 sets' 2 people (of this kind) at each of the 2 prefixes once
        assert sorted(cells.values()) == [1, 1, 1, 1], (pilots, cells)


@pytest.mark.parametrize("make", [grid_study, plane_study], ids=["grid", "plane"])
def test_without_shown_goals_prefixes_are_balanced_over_everyone(http, make):
    config = make(2)
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    for _ in range(6):
        assert take_part(http, config["slug"]) == 2
    cells = cells_of(http, config["slug"])
    assert len({s for s, _, _ in cells}) == 1  # everyone saw every goal
    per_trajectory = [[n for (_, t, _), n in cells.items() if t == trajectory] for trajectory in range(2)]
    assert [sorted(counts) for counts in per_trajectory] == [[3, 3], [3, 3]]


def test_the_panel_sets_peoples_share_beside_the_model_of_the_sets_they_saw(http):
    sets = [[0, 1], [0, 1, 2]]
    config = grid_study(1, prefix_fractions=[0.5], shown_goals=sets)
    slug = config["slug"]
    assert http.post(STUDIES, json=config, headers=ADMIN).status_code == 201
    env = cached_workspace("env2")
    probabilities = env.goal_probabilities(env.read_path(GRID_PATHS[0][:5]))[-1]  # 0.5 of 9 steps: 4 steps
    p = [shown_target_probability(probabilities, target=0, shown_goals=s) for s in sets]
    assert abs(p[0] - p[1]) > 1e-3  # the two sets' models differ at this prefix

    def model_p() -> float:
        panel = http.get(f"{STUDIES}/{slug}/judgement", headers=ADMIN).json()
        [prefix] = panel["trajectories"][0]["prefixes"]
        assert prefix["prefix_length"] == 4
        return float(prefix["model_p_target"])

    assert model_p() == pytest.approx((p[0] + p[1]) / 2, abs=1e-12)  # no answer yet: the sets alike
    for _ in range(3):  # sets [0, 1], [0, 1, 2], [0, 1]: two answers from the first, one from the second
        assert take_part(http, slug) == 1
    assert model_p() == pytest.approx((2 * p[0] + p[1]) / 3, abs=1e-12)
    # the curves start (t = 0) as the model's P of those sets too, the prior renormalised over each
    start = env.goal_probabilities(env.read_path(GRID_PATHS[0][:1]))[0]
    p0 = (2 * shown_target_probability(start, target=0, shown_goals=sets[0])
          + shown_target_probability(start, target=0, shown_goals=sets[1])) / 3  # fmt: skip
    row = http.get(f"{STUDIES}/{slug}/judgement", headers=ADMIN).json()["trajectories"][0]
    [prefix] = row["prefixes"]
    assert row["model_legibility_same_points"] == pytest.approx(
        sampled_legibility([p0, prefix["model_p_target"]], [0, 4], length=9), abs=1e-12
    )
    assert row["human_legibility"] == pytest.approx(
        sampled_legibility([p0, prefix["human_p_target"]], [0, 4], length=9), abs=1e-12
    )
