"""``legibility simulate --shaping`` through subprocesses, and where learned trajectories stand."""

from __future__ import annotations

import csv
import json

import pytest
from sqlalchemy import select

from legibility.environment import PRESETS
from legibility.frontier import frontier_legibility, shortest_length
from server.db import Database
from server.models import Condition, Study


def test_simulate_with_two_shaping_forms_gives_one_family_each(cli, tmp_path):
    args = ["--env", "env1", "env5", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "12", "--episodes", "60"]
    both = json.loads(
        cli("simulate", *args, "--shaping", "paper", "cost", "--json", "--out", str(tmp_path / "out"),
            "--figures", str(tmp_path / "fig")).stdout
    )["results"]  # fmt: skip
    assert [(r["shaping"], r["env"], r["algorithm"]) for r in both] == [
        (s, e, a) for s in ("paper", "cost") for e in ("env1", "env5") for a in ("Q-L", "Q-OBS-P")
    ]
    # each form alone gives the same numbers: the Mann-Whitney test is within each form
    for shaping in ("paper", "cost"):
        alone = json.loads(cli("simulate", *args, "--shaping", shaping, "--json").stdout)["results"]
        assert alone == [r for r in both if r["shaping"] == shaping]
    # no --shaping: each algorithm its own best measured form, named in every row: Q-L's is
    # the paper's (plain Q-learning), the observer learner's policy shaping; the sessions are
    # those of each form alone, one family of tests against Q-L as before
    default = json.loads(cli("simulate", *args, "--json").stdout)["results"]
    assert [(r["env"], r["algorithm"], r["shaping"]) for r in default] == [
        (e, a, s) for e in ("env1", "env5") for a, s in (("Q-L", "paper"), ("Q-OBS-P", "policy"))
    ]
    policy = json.loads(cli("simulate", *args, "--shaping", "policy", "--json").stdout)["results"]
    alone = {(r["env"], r["algorithm"], r["shaping"]): r for r in both + policy}
    for r in default:
        same = alone[(r["env"], r["algorithm"], r["shaping"])]
        for key in ("sessions", "successes", "mean_legibility", "sem", "mean_length", "shortest_share"):
            assert r[key] == same[key], (r["algorithm"], key)
    text = cli("simulate", *args).stdout.splitlines()
    assert text[0].split()[:3] == ["env", "algorithm", "shaping"]
    assert [line.split()[:3] for line in text[1:]] == [[e, a, s] for e, a, s in
                                                        ((r["env"], r["algorithm"], r["shaping"]) for r in default)]
    # the figures of each form, and the frontier figure of every environment
    for name in ("shaping-paper/legibility.png", "shaping-cost/trajectories_env5.png", "frontier_env1.png",
                 "frontier_env5.png"):  # fmt: skip
        assert (tmp_path / "fig" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "out" / "sessions.csv") as f:
        sessions = list(csv.DictReader(f))
    assert len(sessions) == 2 * 2 * 2 * 12
    for row in sessions:
        env = PRESETS[row["env"]]
        if row["reached"] == "True":
            length = int(row["trajectory_length"])
            assert len(json.loads(row["trajectory"])) == length + 1
            assert float(row["frontier_legibility"]) == frontier_legibility(env, length)
            assert float(row["frontier_gap"]) == pytest.approx(
                frontier_legibility(env, length) - float(row["legibility"])
            )
            assert float(row["frontier_gap"]) >= -1e-12
        else:
            assert row["frontier_gap"] == ""
    for r in both:
        ok = [
            s
            for s in sessions
            if (s["env"], s["algorithm"], s["shaping"], s["reached"])
            == (r["env"], r["algorithm"], r["shaping"], "True")
        ]
        lengths = [int(s["trajectory_length"]) for s in ok]
        assert r["successes"] == len(ok)
        assert r["mean_length"] == pytest.approx(sum(lengths) / len(ok))
        shortest = shortest_length(PRESETS[r["env"]])
        assert r["shortest_share"] == pytest.approx(sum(n == shortest for n in lengths) / len(ok))
        assert r["mean_frontier_gap"] == pytest.approx(sum(float(s["frontier_gap"]) for s in ok) / len(ok))


def test_the_cost_form_stops_the_observer_learner_circling_the_target(cli):
    """env1's Q-OBS-P with the paper's form learns detours; with the cost form, shortest paths."""
    args = ["--env", "env1", "--algorithm", "Q-OBS-P", "--sessions", "40", "--episodes", "120", "--json"]
    paper, cost = (
        json.loads(cli("simulate", *args, "--shaping", shaping).stdout)["results"][0]
        for shaping in ("paper", "cost")
    )
    assert cost["successes"] > paper["successes"]
    assert cost["shortest_share"] > 0.9 > paper["shortest_share"]
    assert cost["mean_length"] < paper["mean_length"]
    assert 0.875 - cost["mean_legibility"] < 0.03


def test_potential_shaping_runs_for_state_observers_and_is_refused_for_q_obs_l(cli):
    args = ["--env", "env3", "--sessions", "4", "--episodes", "10", "--shaping", "potential", "--json"]
    results = json.loads(cli("simulate", *args, "--algorithm", "Q-L", "Q-OBS-D", "Q-OBS-P").stdout)["results"]
    assert [r["shaping"] for r in results] == ["potential"] * 3
    refused = cli("simulate", *args, "--algorithm", "Q-OBS-L", check=False)
    assert refused.returncode == 2
    assert "shaping: 'potential' needs an observer whose O-hat is a function of the cell" in refused.stderr
    assert "Q-OBS-L" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
    bad = cli("simulate", "--env", "env1", "--shaping", "bonus", check=False)
    assert bad.returncode == 2 and "--shaping" in bad.stderr


def test_simulate_db_keeps_each_form_as_its_own_condition(cli, tmp_path):
    url = f"sqlite:///{tmp_path / 'sim.sqlite'}"
    cli("simulate", "--env", "env1", "--algorithm", "Q-OBS-P", "--sessions", "3", "--episodes", "10",
        "--shaping", "paper", "cost", "--db", url, "--db-prefix", "forms", "--json")  # fmt: skip
    db = Database(url)
    with db.transaction() as session:
        names = session.scalars(select(Condition.name).order_by(Condition.id)).all()
    db.dispose()
    assert names == ["Q-OBS-P paper", "Q-OBS-P cost"]
    # without --shaping each algorithm is one condition, in its own form, named so by the study
    cli("simulate", "--env", "env1", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "2", "--episodes", "5",
        "--db", url, "--db-prefix", "defaults", "--json")  # fmt: skip
    db = Database(url)
    with db.transaction() as session:
        study = session.scalars(select(Study).where(Study.slug == "defaults-env1")).one()
        conditions = [(c["name"], c["shaping"]) for c in study.config["conditions"]]
    db.dispose()
    assert conditions == [("Q-L", "paper"), ("Q-OBS-P", "policy")]


def test_the_cost_form_reaches_the_target_by_near_frontier_paths_in_the_paper_protocol():
    """Issue 15's targets, 100 sessions x 120 episodes, seed 0, with the cost form."""
    from legibility.experiment import paper_protocol, run_experiments, summarize
    from legibility.frontier import best_path

    observers = ["Q-OBS-D", "Q-OBS-P", "Q-OBS-L"]
    sessions = run_experiments(paper_protocol(algorithms=["Q-L", *observers], shaping="cost"))
    summary = summarize(sessions).set_index(["env", "algorithm"])
    for env in ("env1", "env2", "env3", "env5"):
        for alg in observers:
            assert summary.loc[(env, alg), "success_rate"] >= 0.97, (env, alg)
    for env in ("env1", "env2", "env3"):
        best = best_path(PRESETS[env], shortest_length(PRESETS[env])).legibility
        for alg in observers:
            assert best - summary.loc[(env, alg), "mean_legibility"] < 0.03, (env, alg)
    ok = sessions[(sessions["env"] == "env5") & (sessions["algorithm"] == "Q-OBS-P") & sessions["reached"]]
    straight = [[r, 4] for r in range(8, 0, -1)]
    assert sum(path == straight for path in ok["trajectory"]) >= 0.95 * len(ok)
