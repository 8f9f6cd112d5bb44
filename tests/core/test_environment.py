import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from legibility.environment import PRESETS, Environment, IllegalPath, InvalidEnvironment
from legibility.gym_env import GridEnv
from tests.factories import WALLED


def test_presets_match_design():
    assert list(PRESETS) == ["env1", "env2", "env3", "env4", "env5"]
    env4 = PRESETS["env4"]
    assert env4.start == (8, 4) and env4.goals == ((0, 1), (2, 1), (0, 4)) and env4.target == 0
    assert (env4.rows, env4.cols) == (9, 9)


def test_distances_are_manhattan_without_walls_and_shortest_paths_with_walls():
    env1 = PRESETS["env1"]
    for cell in [(8, 4), (0, 0), (5, 8)]:
        assert env1.goal_distances[env1.index(cell)].tolist() == [
            abs(cell[0] - g[0]) + abs(cell[1] - g[1]) for g in env1.goals
        ]
    walled = Environment.from_dict(WALLED)
    # (2,0) -> (0,0) must go round the wall at (1,0): 4 steps, not 2.
    assert walled.goal_distances[walled.index((2, 0))].tolist() == [4, 2]
    assert walled.goal_distances[walled.index((1, 0))].tolist() == [-1, -1]


def test_moves_off_grid_or_into_walls_stay():
    walled = Environment.from_dict(WALLED)
    assert walled.move((2, 0), 0) == (2, 0)  # up into the wall
    assert walled.move((2, 0), 2) == (2, 0)  # left off the grid
    assert walled.move((2, 0), 3) == (2, 1)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"start": [9, 0]}, "start"),
        ({"goals": [[0, 0], [0, 0]]}, "goals[1]"),
        ({"goals": [[0, 0], [1, 0]]}, "goals[1]"),  # on the wall
        ({"walls": [[1, 0], [3, 3]]}, "walls"),
        ({"target": 2}, "target"),
        ({"prior": [1.0]}, "prior"),
        ({"prior": [1.0, -1.0]}, "prior"),
        ({"walls": [[1, 0], [1, 1], [1, 2]]}, "goals[0]"),  # unreachable
        ({"rows": 0}, "rows"),
        ({"colour": "red"}, "colour"),
        ({"goals": [[0, "a"]]}, "goals[0]"),
    ],
)
def test_invalid_environments_name_the_field(change, field):
    with pytest.raises(InvalidEnvironment) as info:
        Environment.from_dict({**WALLED, **change})
    assert info.value.field == field
    assert str(info.value).startswith(field)


def test_environment_round_trips_through_json(tmp_path):
    env = Environment.from_dict({**WALLED, "prior": [1, 3]})
    path = tmp_path / "env.json"
    path.write_text(json.dumps(env.to_dict()))
    assert Environment.from_file(path) == env


def test_path_validation_names_the_first_illegal_step():
    env1 = PRESETS["env1"]
    assert env1.validate_path([[8, 4], [7, 4]]) == [(8, 4), (7, 4)]
    with pytest.raises(IllegalPath) as info:
        env1.validate_path([[8, 4], [7, 4], [5, 4]])
    assert info.value.index == 2
    with pytest.raises(IllegalPath) as info:
        env1.validate_path([[7, 4]])
    assert info.value.index == 0
    # staying in place is legal only where a move is blocked
    with pytest.raises(IllegalPath) as info:
        env1.validate_path([[8, 4], [7, 4], [7, 4]])
    assert info.value.index == 2
    assert env1.validate_path([[8, 4], [8, 4]]) == [(8, 4), (8, 4)]  # down is off the grid


def test_gymnasium_contract():
    env = GridEnv("env1")
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs == PRESETS["env1"].start_index and info["cell"] == (8, 4)
    np.testing.assert_allclose(info["goal_probabilities"], [0.5, 0.5])
    obs, reward, terminated, truncated, info = env.step(1)  # down: off the grid, stays
    assert (obs, reward, terminated, truncated) == (PRESETS["env1"].start_index, -0.2, False, False)
    obs, reward, *_ = env.step(0)
    assert info["cell"] == (8, 4) and reward == -0.1
    with pytest.raises(ValueError, match="action"):
        env.step(7)


def test_gymnasium_episode_terminates_at_target_and_truncates():
    env = GridEnv("env1")
    env.reset()
    rewards = [env.step(0)[1] for _ in range(5)]  # up to (3, 4)
    for _ in range(2):
        env.step(3)
    *_, terminated, truncated, info = env.step(0)
    *_, terminated, truncated, info = env.step(3)
    assert info["cell"] == (2, 7) and terminated and not truncated
    assert rewards == [-0.1] * 5
    from legibility.parameters import LearningParameters

    short = GridEnv("env1", LearningParameters(max_steps=3))
    short.reset()
    results = [short.step(1) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True] and not any(r[2] for r in results)
