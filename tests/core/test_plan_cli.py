"""`legibility plan` as a user runs it: a separate process."""

from __future__ import annotations

import json

from tests.factories import run_cli


def test_plan_json_curves_and_figure(tmp_path):
    figure = tmp_path / "plan.png"
    proc = run_cli(
        "plan", "--env", "env1", "--population", "nearest", "--runs", "6", "--episodes", "60",
        "--budget", "120", "--round-guesses", "60", "--every-step-budgets", "60", "--figure", str(figure),
        "--json",
    )  # fmt: skip
    plan = json.loads(proc.stdout)
    assert plan["env"] == "env1" and plan["runs"] == 6 and plan["population"]["kind"] == "nearest"
    assert plan["shaping"] == "cost"  # no --shaping: a human condition's default form, named
    by_name = {s["strategy"]: s for s in plan["strategies"]}
    assert set(by_name) == {"learned", "every-step"}
    learned = [p["guesses"] for p in by_name["learned"]["curve"]]
    assert learned == [0, 30, 60, 90, 120]  # a version every half round, the budget spent exactly
    every = [p["guesses"] for p in by_name["every-step"]["curve"]]
    assert every == [0, 60]  # 60 guesses over 6 runs: the first 10 steps of each
    assert by_name["learned"]["curve"][0] == plan["baseline"]
    for s in plan["strategies"]:
        for p in s["curve"]:
            assert 0 <= p["success_rate"] <= 1
        if s["guesses_to_target"] is not None:
            assert s["participants_to_target"] == -(-s["guesses_to_target"] // 20)
    assert figure.stat().st_size > 10_000 and figure.read_bytes()[:4] == b"\x89PNG"
    assert b"<svg" in figure.with_suffix(".svg").read_bytes()[:400]


def test_plan_text_output_names_the_target():
    proc = run_cli("plan", "--env", "env5", "--runs", "4", "--episodes", "30", "--budget", "40",
                   "--round-guesses", "40", "--every-step-budgets", "8", "--target", "0.99")  # fmt: skip
    assert "target mean λ 0.990" in proc.stdout and "the cost form" in proc.stdout
    assert proc.stdout.count("target not reached") == 2


def test_plan_refuses_bad_input_in_one_line():
    for args, expected in [
        (("--budget", "0"), "--budget: out of range"),
        (("--lapse", "1.5"), "--lapse: out of range"),
        (("--runs", "0"), "--runs: out of range"),
        (("--target", "2"), "--target: out of range"),  # λ is at most 1
        (("--rationality", "inf"), "--rationality: out of range"),
    ]:
        proc = run_cli("plan", "--env", "env1", *args, check=False)
        assert proc.returncode == 2
        assert proc.stderr.strip().splitlines() == [f"legibility plan: error: {expected}"]
    proc = run_cli("plan", "--env", "env9", check=False)
    assert proc.returncode == 2 and "env9" in proc.stderr


def test_plan_figure_when_no_run_reaches_the_target(tmp_path):
    figure = tmp_path / "none.png"
    proc = run_cli("plan", "--env", "env1", "--runs", "2", "--episodes", "3", "--budget", "20",
                   "--every-step-budgets", "4", "--figure", str(figure), "--json")  # fmt: skip
    plan = json.loads(proc.stdout)
    assert plan["baseline"]["success_rate"] == 0 and plan["baseline"]["mean_legibility"] is None
    assert figure.read_bytes()[:4] == b"\x89PNG" and figure.with_suffix(".svg").exists()
