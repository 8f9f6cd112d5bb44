import json

import pytest

from legibility.environment import PRESETS, Environment
from legibility.frontier import best_path, frontier, shortest_length
from legibility.inference import legibility

SMALL = [
    Environment.from_dict(
        {"name": "walled", "rows": 3, "cols": 4, "start": [2, 0], "goals": [[0, 3], [0, 0], [2, 3]],
         "walls": [[1, 1], [1, 2]], "prior": [1, 3, 2]}
    ),
    Environment.from_dict(
        {"name": "corridor", "rows": 4, "cols": 3, "start": [3, 1], "goals": [[0, 2], [0, 0]],
         "walls": [[2, 0], [1, 2]], "prior": [2, 1], "target": 0}
    ),
    Environment.from_dict(  # the target is goal 1 here, behind the alternative
        {"name": "behind", "rows": 3, "cols": 3, "start": [2, 2], "goals": [[1, 0], [0, 0]], "target": 1}
    ),
]  # fmt: skip


def brute_force(env: Environment, length: int) -> float | None:
    """The best lambda of every legal path of ``length`` steps that first reaches the target at the end."""
    target = env.goals[env.target]
    best: float | None = None

    def extend(path: list) -> None:
        nonlocal best
        if len(path) - 1 == length:
            if path[-1] == target:
                value = legibility(env, path)
                best = value if best is None else max(best, value)
            return
        if path[-1] == target:
            return  # reached too early
        for nxt in sorted({env.move(path[-1], a) for a in range(4)}):
            extend([*path, nxt])

    extend([env.start])
    return best


@pytest.mark.parametrize("env", SMALL, ids=lambda e: e.name)
def test_the_frontier_equals_brute_force_enumeration(env):
    shortest = shortest_length(env)
    assert best_path(env, shortest - 1).legibility is None
    for point in frontier(env, extra=5):
        expected = brute_force(env, point.length)
        if expected is None:
            assert point.legibility is None and point.path is None
            continue
        assert point.legibility == pytest.approx(expected, rel=0, abs=1e-12)
        path = env.validate_path([list(c) for c in point.path])  # legal moves from the start
        assert len(path) - 1 == point.length
        assert path[-1] == env.goals[env.target] and env.goals[env.target] not in path[:-1]
        assert point.legibility == legibility(env, path)


def test_the_shortest_length_values_of_the_presets():
    values = {name: round(frontier(env, extra=0)[0].legibility, 3) for name, env in PRESETS.items()}
    assert values == {"env1": 0.875, "env2": 0.821, "env3": 0.781, "env4": 0.483, "env5": 0.388}
    assert frontier(PRESETS["env5"], extra=0)[0].path == tuple((r, 4) for r in range(8, 0, -1))


def test_frontier_cli_json_contract(cli, tmp_path):
    data = json.loads(cli("frontier", "--env", "env1", "--json").stdout)
    assert data["env"] == "env1"
    assert [p["length"] for p in data["frontier"]] == list(range(9, 16))  # default --extra 6
    assert round(data["frontier"][0]["legibility"], 3) == 0.875
    for point in data["frontier"]:
        scored = json.loads(
            cli("score", "--env", "env1", "--path", json.dumps(point["path"]), "--json").stdout
        )
        assert scored["legibility"] == point["legibility"] and scored["length"] == point["length"]
    env_file = tmp_path / "walled.json"
    env_file.write_text(json.dumps(SMALL[0].to_dict()))
    data = json.loads(cli("frontier", "--env-file", str(env_file), "--extra", "2", "--json").stdout)
    assert data["env"] == "walled" and len(data["frontier"]) == 3
    assert data["frontier"][0]["legibility"] == pytest.approx(
        brute_force(SMALL[0], data["frontier"][0]["length"])
    )
    text = cli("frontier", "--env", "env5", "--extra", "1").stdout
    assert "0.3883" in text and "[1, 4]" in text


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["frontier", "--env", "env1", "--extra", "-1"], "--extra"),
        (["frontier", "--env", "env1", "--extra", "100000"], "--extra: must be between 0 and 200"),
        (["frontier", "--env", "nope"], "error: env: unknown environment 'nope'"),
        (["frontier"], "--env"),
    ],
)
def test_frontier_cli_refuses_bad_arguments_in_one_line(cli, args, message):
    proc = cli(*args, check=False)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
