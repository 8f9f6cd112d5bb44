import json

import pytest

from legibility.environment import PRESETS

ENV5_STRAIGHT = json.dumps([[r, 4] for r in range(8, 0, -1)])


def test_envs_lists_presets(cli):
    data = json.loads(cli("envs", "--json").stdout)
    assert [e["name"] for e in data["environments"]] == list(PRESETS)
    assert data["environments"][0]["goals"] == [[2, 7], [2, 1]]
    assert "env3" in cli("envs").stdout


def test_score_json_contract(cli):
    data = json.loads(cli("score", "--env", "env5", "--path", ENV5_STRAIGHT, "--json").stdout)
    assert round(data["legibility"], 3) == 0.388
    assert data["length"] == 7 and len(data["target_probability"]) == 8
    assert data["target_probability"][0] == pytest.approx(1 / 3)


def test_score_with_env_file(cli, tmp_path):
    env_file = tmp_path / "walled.json"
    env_file.write_text(
        json.dumps(
            {"name": "w", "rows": 3, "cols": 3, "start": [2, 0], "goals": [[0, 0], [2, 2]], "walls": [[1, 0]]}
        )
    )
    data = json.loads(
        cli("score", "--env-file", str(env_file), "--path", "[[2,0],[2,1],[1,1]]", "--json").stdout
    )
    assert data["target_probability"][1] == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["score", "--env", "env5", "--path", "[[8,4],[6,4]]"], "path[1]"),
        (["score", "--env", "env5", "--path", "[[8,4"], "--path"),
        (["score", "--env", "nope", "--path", "[[8,4]]"], "unknown environment"),
        (["score", "--env-file", "/nonexistent.json", "--path", "[[8,4]]"], "cannot read"),
        (["simulate", "--env", "env1", "--algorithm", "Q-X"], "--algorithm"),
        (["simulate", "--env", "env1", "--sessions", "0"], "--sessions"),
        (["simulate", "--env", "env1", "--alpha", "3"], "alpha"),
        (["simulate"], "--env"),
        (["simulate", "--env", "env1", "--engine", "gpu"], "--engine"),
    ],
)
def test_bad_arguments_exit_nonzero_with_one_line(cli, args, message):
    proc = cli(*args, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_invalid_env_file_names_the_field(cli, tmp_path):
    env_file = tmp_path / "bad.json"
    env_file.write_text(json.dumps({"rows": 3, "cols": 3, "start": [2, 0], "goals": [[0, 0], [0, 0]]}))
    proc = cli("simulate", "--env-file", str(env_file), check=False)
    assert proc.returncode == 2 and "goals[1]" in proc.stderr


def test_simulate_json_contract_and_figures(cli, tmp_path):
    proc = cli(
        "simulate", "--env", "env1", "env5", "--algorithm", "all", "--sessions", "8", "--episodes", "40",
        "--seed", "3", "--json", "--figures", str(tmp_path / "fig"), "--out", str(tmp_path / "out"),
    )  # fmt: skip
    assert proc.stderr == ""  # quiet under --json
    results = json.loads(proc.stdout)["results"]
    assert [(r["env"], r["algorithm"]) for r in results] == [
        (e, a) for e in ("env1", "env5") for a in ("Q-L", "Q-OBS-D", "Q-OBS-P", "Q-OBS-L")
    ]
    for r in results:
        assert r["sessions"] == 8 and 0 <= r["successes"] <= 8
        assert {"mean_legibility", "sem", "p_value_vs_q_l"} <= set(r)
        assert (r["p_value_vs_q_l"] is None) == (r["algorithm"] == "Q-L")
    for name in ("trajectories_env1.png", "trajectories_env5.png", "legibility.png"):
        assert (tmp_path / "fig" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "out" / "summary.csv").read_text().startswith("env,algorithm,shaping,sessions")
    # The same seed again, on the portable engine: the same results to the last digit.
    again = json.loads(
        cli("simulate", "--env", "env1", "env5", "--sessions", "8", "--episodes", "40", "--seed", "3",
            "--engine", "numpy", "--json").stdout
    )  # fmt: skip
    assert again["results"] == results


def test_simulate_parameter_sweep(cli):
    args = ["--algorithm", "Q-L", "Q-OBS-P", "--sessions", "5", "--episodes", "20", "--alpha", "0.5", "0.9"]
    results = json.loads(cli("simulate", "--env", "env1", *args, "--json").stdout)["results"]
    assert [(r["alpha"], r["algorithm"]) for r in results] == [
        (0.5, "Q-L"), (0.5, "Q-OBS-P"), (0.9, "Q-L"), (0.9, "Q-OBS-P"),
    ]  # fmt: skip
