"""The single learner on Python scalars against main's step-by-step learner (``main_learner``,
main 7bec31c's legibility/learner.py verbatim): the same snippets, O-hats, outcomes, Q-table bits,
greedy rollouts and state text, over whole runs, through JSON round trips at random points, and
through ``advance_with_model`` driven the way the server's participant loop drives a run."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable
from typing import Any

import main_learner
import numpy as np
import pytest

import legibility.learner as learner_module
from legibility.engines import compiled_available
from legibility.environment import PRESETS, Environment, cached_environment
from legibility.learner import (
    EpisodeEnd,
    JudgedSteps,
    PrefixTest,
    Snippet,
    StepLearner,
    StepRecord,
    is_readable_end,
)
from legibility.observers import ALGORITHMS, Observer, Prefixes, ProbabilityObserver, make_observer
from legibility.parameters import SHAPINGS, LearningParameters
from legibility.planning import is_readable_prefix
from tests.factories import WALLED_GRID

WALLED = Environment.from_dict(WALLED_GRID)
ENVS = {"env1": PRESETS["env1"], "env2": PRESETS["env2"], "env3": PRESETS["env3"], "walled": WALLED}
#: Every algorithm with every shaped reward it takes (Q-OBS-L's O-hat is not a function of the cell).
#: main's learner knows the reward-shaping forms only (policy shaping came after it).
REWARD_SHAPINGS = [shaping for shaping in SHAPINGS if shaping != "policy"]
ALGORITHM_SHAPINGS = [
    (algorithm, shaping)
    for shaping in REWARD_SHAPINGS
    for algorithm in ALGORITHMS
    if not (shaping == "potential" and algorithm == "Q-OBS-L")
]
Learner = StepLearner | main_learner.StepLearner


def bits(x: float | None) -> bytes | None:
    return None if x is None else struct.pack("<d", x)


def rollout(learner: Learner) -> tuple[Any, ...]:
    g = learner.greedy()
    return g.cells, g.reached, bits(g.legibility)


def snippet_of(learner: Learner) -> tuple[Any, ...]:
    s = learner.propose()
    assert s is not None
    return s.episode, s.steps, s.action, s.indices, s.cells


def counters(learner: Learner) -> tuple[Any, ...]:
    return (learner.episode, learner.step, learner.steps_trained, learner.position, list(learner.trajectory),
            learner.done, learner.q.tobytes())  # fmt: skip


def params_for(env_name: str, shaping: str) -> LearningParameters:
    # short episodes on the walled grid, so that truncation happens too
    return LearningParameters(shaping=shaping, max_steps=25 if env_name == "walled" else 1000)


def same_state(fast: StepLearner, oracle: main_learner.StepLearner) -> None:
    assert fast.to_json() == oracle.to_json()
    assert fast.to_state() == oracle.to_state()
    assert counters(fast) == counters(oracle)


def round_trip(
    fast: StepLearner, oracle: main_learner.StepLearner, rng: np.random.Generator
) -> tuple[StepLearner, main_learner.StepLearner]:
    """Restore one or both from the other's text (main's text read by the new code, and back)."""
    same_state(fast, oracle)
    way = int(rng.integers(3))
    if way == 0:
        return StepLearner.from_json(fast.to_json()), oracle
    if way == 1:
        return StepLearner.from_json(oracle.to_json().encode()), oracle
    return fast, main_learner.StepLearner.from_json(fast.to_json())


def one_step(
    fast: StepLearner, oracle: main_learner.StepLearner, observer: Observer, rng: np.random.Generator
) -> None:
    """propose (or not: feedback draws the step itself), model_feedback, feedback, on both."""
    if rng.random() < 0.8:
        assert snippet_of(fast) == snippet_of(oracle)
    o_hat = fast.model_feedback(observer)
    assert bits(o_hat) == bits(oracle.model_feedback(observer))
    here = None
    if fast.params.shaping == "potential":
        here = fast.state_feedback(observer)
        assert bits(here) == bits(oracle.state_feedback(observer))
    a, b = fast.feedback(o_hat, o_hat_here=here), oracle.feedback(o_hat, o_hat_here=here)
    assert (a.reward, a.o_hat, a.terminated, a.truncated, a.episode) == (
        b.reward, b.o_hat, b.terminated, b.truncated, b.episode)  # fmt: skip
    if a.terminated or a.truncated:
        assert rollout(fast) == rollout(oracle)


@pytest.mark.parametrize("env_name", list(ENVS))
@pytest.mark.parametrize(("algorithm", "shaping"), ALGORITHM_SHAPINGS)
def test_whole_runs_step_by_step_equal_mains_learner_through_random_round_trips(env_name, algorithm, shaping):
    env, observer = ENVS[env_name], make_observer(algorithm)
    params = params_for(env_name, shaping)
    # a seed of the case's name that is the same in every process (hash() of strings is not)
    rng = np.random.default_rng(zlib.crc32(f"{env_name} {algorithm} {shaping}".encode()))
    fast = StepLearner(env, seed=3, run=2, episodes=10, params=params)
    oracle = main_learner.StepLearner(env, seed=3, run=2, episodes=10, params=params)
    trips = 0
    while not oracle.done:
        one_step(fast, oracle, observer, rng)
        if rng.random() < 0.05:
            fast, oracle = round_trip(fast, oracle, rng)
            trips += 1
    assert trips > 3 and fast.done and fast.propose() is None
    same_state(fast, oracle)
    assert rollout(fast) == rollout(oracle)


def test_a_pending_step_survives_the_round_trip_both_ways():
    fast = StepLearner(PRESETS["env1"], seed=0, run=4, episodes=3)
    oracle = main_learner.StepLearner(PRESETS["env1"], seed=0, run=4, episodes=3)
    observer = make_observer("Q-OBS-L")
    for _ in range(30):
        fast.feedback(fast.model_feedback(observer))
        oracle.feedback(oracle.model_feedback(observer))
    assert snippet_of(fast) == snippet_of(oracle)  # now pending on both
    text = oracle.to_json()
    assert json.loads(text)["pending"] is not None and fast.to_json() == text
    restored = StepLearner.from_json(text)
    assert restored.to_json() == text  # before propose() could draw it again
    assert restored.propose() == fast.propose()
    assert bits(restored.model_feedback(observer)) == bits(oracle.model_feedback(observer))


# ------------------------------------------------------------ the server's loops
def person(snippet: Snippet) -> float:
    """A deterministic stand-in for people's answer to a snippet."""
    return (sum(snippet.indices) * 7919 + snippet.steps) % 11 / 10.0


def end_of(
    learner: Learner, terminated: bool, truncated: bool, trajectory: tuple[int, ...]
) -> tuple[Any, ...]:
    return terminated, truncated, trajectory, rollout(learner)


def record_row(record: StepRecord) -> tuple[Any, ...]:
    end = record.end
    end_row = None if end is None else (end.terminated, end.truncated, end.trajectory,
                                        (end.greedy.cells, end.greedy.reached, bits(end.greedy.legibility)))  # fmt: skip
    return record.seq, record.episode, record.step, bits(record.o_hat), "model", end_row


def oracle_step(
    oracle: main_learner.StepLearner, o_hat: float, source: str, here: float | None = None
) -> tuple:
    """What the server's _apply records of one step of main's learner."""
    snippet = oracle.propose()
    assert snippet is not None
    seq = oracle.steps_trained
    outcome = oracle.feedback(o_hat, o_hat_here=here)
    end = None
    if outcome.terminated or outcome.truncated:
        end = end_of(oracle, outcome.terminated, outcome.truncated, snippet.indices)
    return seq, snippet.episode, snippet.steps, bits(o_hat), source, end


def oracle_human_run(
    oracle: main_learner.StepLearner, fallback: Observer, stop: Callable[[Any], bool]
) -> list:
    """main's learner driven as server/runs/service.py's _advance_human and resolve_snippet do."""
    rows = []
    while not oracle.done:
        snippet = oracle.propose()
        assert snippet is not None
        if stop(snippet):
            rows.append(oracle_step(oracle, person(snippet), "person"))
        else:
            rows.append(oracle_step(oracle, oracle.model_feedback(fallback), "model"))
    return rows


def fast_human_run(
    fast: StepLearner, fallback: Observer, stop: Callable[[Snippet], bool], stop_at: PrefixTest | None = None
) -> tuple[list, int]:
    """The same run through advance_with_model (told ``stop_at`` if given, else ``stop``); the
    state goes through JSON at every wait."""
    rows: list = []
    waits = 0
    while True:
        records = fast.advance_with_model(fallback, stop_at=stop_at) if stop_at else fast.advance_with_model(
            fallback, stop=stop)  # fmt: skip
        rows.extend(record_row(r) for r in records)
        if fast.done:
            return rows, waits
        snippet = fast.propose()
        assert snippet is not None and stop(snippet)
        waits += 1
        fast = StepLearner.from_json(fast.to_json())  # the run is stored while people judge
        assert fast.propose() == snippet
        seq = fast.steps_trained
        outcome = fast.feedback(person(snippet))
        end = end_of(fast, outcome.terminated, outcome.truncated, snippet.indices) if (
            outcome.terminated or outcome.truncated) else None  # fmt: skip
        rows.append((seq, snippet.episode, snippet.steps, bits(person(snippet)), "person", end))


@pytest.fixture(params=["compiled", "python"])
def stretch(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test of a whole run twice: a per-cell observer's steps through the compiled stretch
    (the kernel's ``stretch``, when built) and through the Python steps."""
    if request.param == "python":
        monkeypatch.setattr(learner_module, "_stretch_kernel", lambda: None)
    elif not compiled_available():
        pytest.fail("the compiled loop is not built (make install builds it; CI requires it)")
    return str(request.param)


@pytest.mark.parametrize("env_name", ["env1", "walled"])
@pytest.mark.parametrize(("fallback", "shaping"), [("Q-OBS-P", "paper"), ("Q-OBS-D", "cost"), ("Q-OBS-L", "paper"),
                                                   ("Q-L", "cost")])  # fmt: skip
@pytest.mark.parametrize(("every", "cells"), [(1, 20), (3, 6)])
@pytest.mark.parametrize("form", ["snippet", "prefix", "judged"])
def test_advance_with_model_records_what_the_servers_participant_loop_records(env_name, fallback, shaping, every,
                                                                              cells, form, stretch):  # fmt: skip
    """``stop(snippet)``, the cheap ``stop_at`` and ``JudgedSteps`` (what the server tells) judge
    the steps main's learner judges with the snippet it built: is_readable_prefix of its cells,
    every episode but every third one."""
    env, observer = ENVS[env_name], make_observer(fallback)
    params = params_for(env_name, shaping)

    def stop(snippet: Any) -> bool:  # the every-step policy's judges() and a readable prefix
        return snippet.episode % 3 != 1 and (snippet.steps - 1) % every == 0 and is_readable_prefix(
            env, snippet.indices, max_snippet_cells=cells
        )

    def stop_at(*, episode: int, steps: int, moved: bool, last: int) -> bool:
        return episode % 3 != 1 and (steps - 1) % every == 0 and is_readable_end(
            env, cells=steps + 1, moved=moved, last=last, max_snippet_cells=cells
        )

    judged = JudgedSteps(env, max_snippet_cells=cells, every_steps=every,
                         episodes=frozenset(e for e in range(12) if e % 3 != 1))  # fmt: skip
    oracle = main_learner.StepLearner(env, seed=8, run=1, episodes=12, params=params)
    fast = StepLearner(env, seed=8, run=1, episodes=12, params=params)
    expected = oracle_human_run(oracle, observer, stop)
    rows, waits = fast_human_run(fast, observer, stop, {"snippet": None, "prefix": stop_at, "judged": judged}[form])
    assert waits > 10 and sum(r[4] == "model" for r in rows) > 20
    assert sum(r[5] is not None for r in rows) == 12
    assert rows == expected


@pytest.mark.parametrize("env_name", list(ENVS))
def test_the_cheap_stop_test_is_told_what_the_snippet_of_the_step_says(env_name):
    """Before every step of whole runs (round trips through JSON between stops): the episode,
    K, whether the prefix left the start and its last cell are the proposed snippet's, and
    is_readable_end of them is is_readable_prefix of its cells - for prefixes that never left
    the start, that end on a goal, and long ones."""
    env, observer = ENVS[env_name], make_observer("Q-OBS-P")
    rng = np.random.default_rng(len(env_name))
    learner = StepLearner(env, seed=4, run=0, episodes=40, params=params_for(env_name, "paper"))
    kinds: set[tuple[bool, bool, bool]] = set()

    def stop_at(*, episode: int, steps: int, moved: bool, last: int) -> bool:
        snippet = learner.propose()
        assert snippet is not None
        start = snippet.indices[0]
        assert (episode, steps, moved, last) == (
            snippet.episode, snippet.steps, any(c != start for c in snippet.indices), snippet.indices[-1])  # fmt: skip
        for limit in (2, 6, 20, 1000):
            assert is_readable_end(env, cells=steps + 1, moved=moved, last=last, max_snippet_cells=limit) == (
                is_readable_prefix(env, snippet.indices, max_snippet_cells=limit))  # fmt: skip
        kinds.add((moved, last in env.goal_indices, steps + 1 > 20))
        return bool(rng.random() < 0.02)

    stops = 0
    while not learner.done:
        learner.advance_with_model(observer, stop_at=stop_at)
        learner = StepLearner.from_json(learner.to_json())
        stops += 1
        if not learner.done:
            learner.feedback(0.5)
    assert stops > 20
    assert {(False, False, False), (True, True, False), (True, False, False), (True, False, True)} <= kinds, kinds


@pytest.mark.parametrize(("algorithm", "shaping"), ALGORITHM_SHAPINGS)
def test_advance_with_model_in_chunks_is_the_simulated_run_of_train_with_model(algorithm, shaping, stretch):
    """server/runs/service.py train_with_model: up to max_steps model steps, stored, restored, again."""
    env, observer = WALLED, make_observer(algorithm)
    params = params_for("walled", shaping)
    oracle = main_learner.StepLearner(env, seed=2, run=5, episodes=15, params=params)
    potential = shaping == "potential"
    expected = []
    while not oracle.done:
        here = oracle.state_feedback(observer) if potential else None
        expected.append(oracle_step(oracle, oracle.model_feedback(observer), "model", here))
    fast, rows, chunks = StepLearner(env, seed=2, run=5, episodes=15, params=params), [], 0
    while not fast.done:
        records = fast.advance_with_model(observer, max_steps=37)
        assert len(records) == 37 or fast.done
        rows.extend(record_row(r) for r in records)
        fast, chunks = StepLearner.from_json(fast.to_json()), chunks + 1
    assert chunks > 3 and rows == expected
    assert fast.to_json() == oracle.to_json() and fast.advance_with_model(observer) == []


def test_the_compiled_stretch_takes_the_steps_a_per_cell_observer_answers(monkeypatch):
    """A human run's stretches go through the kernel's ``stretch`` for Q-OBS-P under the paper's
    and the cost shaping, not for Q-OBS-L (a prefix's O-hat), the potential shaping (which reads
    the cell left) or a stop test that is only a callable; and the kernel refuses a Q-table of
    the wrong size with an error that names it (nothing stepped)."""
    kernel = learner_module._stretch_kernel()
    assert kernel is not None, "the compiled loop is not built (make install builds it; CI requires it)"
    calls: list[int] = []

    class Counting:
        def __getattr__(self, name: str) -> Any:
            return getattr(kernel, name)

        def stretch(self, *args: Any) -> Any:
            calls.append(len(args[5]))
            return kernel.stretch(*args)

    monkeypatch.setattr(learner_module, "_stretch_kernel", Counting)
    env = PRESETS["env1"]
    judged = JudgedSteps(env, max_snippet_cells=20, episodes=frozenset({2}))  # two episodes to the model first
    for observer, shaping, expected in [("Q-OBS-P", "paper", True), ("Q-OBS-P", "cost", True),
                                        ("Q-OBS-L", "paper", False), ("Q-OBS-P", "potential", False)]:  # fmt: skip
        calls.clear()
        learner = StepLearner(env, seed=3, run=0, episodes=3, params=LearningParameters(shaping=shaping))
        records = learner.advance_with_model(make_observer(observer), stop_at=judged)
        assert records and bool(calls) is expected, (observer, shaping)
        calls.clear()  # restored from its state, the learner's environment is an equal one, not env
        learner = StepLearner.from_json(learner.to_json())
        assert learner.env is not env and learner.feedback(0.5, o_hat_here=0.5) is not None
        learner.advance_with_model(make_observer(observer), stop_at=judged)
        assert bool(calls) is expected, (observer, shaping, "restored")
    calls.clear()
    learner = StepLearner(env, seed=3, run=0, episodes=3)
    learner.advance_with_model(make_observer("Q-OBS-P"), stop_at=lambda **_: False)
    assert not calls and learner.done
    learner = StepLearner(env, seed=3, run=0, episodes=3)
    model = learner._model
    table = learner_module._scalar_source(make_observer("Q-OBS-P"), model).array

    def stretch(**change: Any) -> Any:  # the kernel's arguments, as _advance_compiled passes them
        given = {"q": learner.q.copy(), "moves": model.moves, "table": table, "p": model.p_target_array,
                 "goals": model.goal_mask, "trajectory": [model.start], "start": model.start, "action": -1, "next": -1,
                 **change}  # fmt: skip
        return kernel.stretch(given["q"], given["moves"], given["table"], given["p"], given["goals"],
                              given["trajectory"], [], given["start"], model.target, 0, given["action"], given["next"],
                              50, -1, 1, True, 20, False, 1, 0, 0, 0.5, 0.9, 1.0, 1.0, -0.1, -0.1, 0.0, 0.0)  # fmt: skip

    assert stretch()[0] in (kernel.STRETCH_JUDGED, kernel.STRETCH_TERMINATED, kernel.STRETCH_TRUNCATED)
    for change, message in [({"q": np.zeros(3)}, r"q: \d+ bytes, expected"), ({"p": np.zeros(0)}, "p_target: no cells"),
                            ({"trajectory": []}, "stretch: trajectory: empty"), ({"start": -1}, "stretch: start: not a cell"),
                            ({"trajectory": [10**6]}, "trajectory: cell 1000000 of"),
                            ({"action": 4, "next": 0}, "stretch: action, next: neither")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            stretch(**change)
    assert learner.trajectory == [model.start] and learner.steps_trained == 0
    for wrong in ({"every_steps": 0}, {"max_snippet_cells": 1}):
        with pytest.raises(ValueError, match=f"{next(iter(wrong))}: "):
            JudgedSteps(env, **{"max_snippet_cells": 20, **wrong})


def test_advance_with_model_stops_before_a_step_and_leaves_it_pending():
    fast = StepLearner(PRESETS["env2"], seed=1, run=0, episodes=2)
    observer = make_observer("Q-OBS-P")
    seen: list[Snippet] = []

    def stop(snippet: Snippet) -> bool:
        seen.append(snippet)
        return snippet.steps == 4

    records = fast.advance_with_model(observer, stop=stop)
    assert [r.step for r in records] == [1, 2, 3] and [r.seq for r in records] == [0, 1, 2]
    assert all(isinstance(r, StepRecord) and r.end is None for r in records)
    assert fast.steps_trained == 3 and fast.propose() == seen[-1] and seen[-1].steps == 4
    assert fast.advance_with_model(observer, stop=stop) == []  # still the same pending step
    assert fast.advance_with_model(observer, max_steps=0) == []
    records = fast.advance_with_model(observer)
    ends = [r.end for r in records if r.end is not None]
    assert fast.done and len(ends) == 2 and all(isinstance(e, EpisodeEnd) for e in ends)
    assert ends[-1].greedy == fast.greedy() and ends[0].trajectory[0] == PRESETS["env2"].start_index


def test_advance_with_model_refuses_potential_shaping_with_the_prefix_legibility_before_any_step():
    fast = StepLearner(
        PRESETS["env1"], seed=0, run=0, episodes=1, params=LearningParameters(shaping="potential")
    )
    with pytest.raises(ValueError, match="Q-OBS-L's depends on the whole prefix"):
        fast.advance_with_model(make_observer("Q-OBS-L"))
    assert fast.steps_trained == 0


# -------------------------------------------------------- other observers, Q-tables
class HalfStepObserver(Observer):
    """A custom observer with its own feedback(prefixes): the numpy path answers for it."""

    name = "half-step"

    def feedback(self, prefixes: Prefixes) -> np.ndarray:
        result: np.ndarray = prefixes.p_sum / (prefixes.steps + 1.0) * 0.5
        return result


class DampedProbability(ProbabilityObserver):
    """A subclass that overrides feedback: its cell table must not be read instead."""

    def feedback(self, prefixes: Prefixes) -> np.ndarray:
        result: np.ndarray = prefixes.tables.p_target[prefixes.cell] ** 2
        return result


class OwnTable(Observer):
    """A cell-table observer of its own (a fresh table on every call)."""

    name = "own-table"

    def cell_table(self, tables: Any) -> np.ndarray:
        return np.linspace(0.0, 1.0, tables.n_cells)


@pytest.mark.parametrize("observer", [HalfStepObserver(), DampedProbability(), OwnTable()])
def test_custom_observers_give_mains_bits_through_every_path(observer):
    rng = np.random.default_rng(1)
    fast = StepLearner(WALLED, seed=6, run=0, episodes=6, params=params_for("walled", "paper"))
    oracle = main_learner.StepLearner(WALLED, seed=6, run=0, episodes=6, params=params_for("walled", "paper"))
    for _ in range(40):
        one_step(fast, oracle, observer, rng)
    fast.advance_with_model(observer)
    oracle.train(observer)
    same_state(fast, oracle)


@pytest.mark.parametrize("env", [*PRESETS.values(), WALLED], ids=lambda e: e.name)
def test_greedy_rollouts_equal_mains_on_random_and_tied_q_tables(env):
    """Cycles (the path then repeats to n_cells steps), ties (first action), walls, the target."""
    rng = np.random.default_rng(len(env.name))
    trained = StepLearner(env, seed=0, run=0, episodes=60)
    trained.train(make_observer("Q-OBS-P"))
    oracle = main_learner.StepLearner(env, seed=0, run=0, episodes=1)
    oracle.q = trained.q.copy()
    assert rollout(trained) == rollout(oracle) and trained.greedy().reached
    fast, outcomes = StepLearner(env, seed=0, run=0, episodes=1), []
    for trial in range(200):
        if trial % 4 == 0:  # ties everywhere
            q = rng.integers(0, 3, size=(env.n_cells, 4)).astype(float)
        else:  # the trained table, more or less disturbed
            q = trained.q + rng.normal(scale=[0.003, 0.03, 0.3][trial % 4 - 1], size=trained.q.shape)
        fast.q, oracle.q = q.copy(), q.copy()
        assert rollout(fast) == rollout(oracle)
        outcomes.append(fast.greedy().reached)
    assert 20 < sum(outcomes) < 180


def test_the_q_table_is_the_numpy_array_the_steps_write():
    learner = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1)
    table = learner.q
    learner.feedback(0.5)
    assert learner.q is table and not np.array_equal(
        table, StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1).q
    )
    given = np.zeros((81, 4))
    assert StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1, q=given).q is given  # kept, not copied
    as_float32 = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1, q=given.astype(np.float32))
    assert as_float32.q.dtype == np.float64
    with pytest.raises(ValueError, match=r"q: shape \(80, 4\), expected \(81, 4\)"):
        learner.q = np.zeros((80, 4))


# --------------------------------------------------------------- the state text
def test_states_written_otherwise_are_read_as_main_reads_them():
    """Any JSON of the format: other spacing and key order, no "pending", bytes; and a text whose
    head was read before but repeats a key later (the last one counts, as in json.loads)."""
    oracle = main_learner.StepLearner(WALLED, seed=9, run=3, episodes=4, params=params_for("walled", "cost"))
    for _ in range(33):
        oracle.feedback(oracle.model_feedback(make_observer("Q-OBS-D")))
    state = oracle.to_state()
    state.pop("pending")
    texts = [
        json.dumps(state, indent=2),
        json.dumps(dict(reversed(state.items()))),
        json.dumps(state).encode(),
    ]
    canonical = oracle.to_json()
    StepLearner.from_json(canonical)  # its head is now known
    texts.append(canonical[:-1] + ',"seed":10}')
    texts.append(canonical[:-1] + ',"episode":2}')
    for text in texts:
        fast, expected = StepLearner.from_json(text), main_learner.StepLearner.from_json(text)
        same_state(fast, expected)
        assert (fast.seed, fast.run, fast.episodes, fast.env, fast.params) == (
            expected.seed, expected.run, expected.episodes, expected.env, expected.params)  # fmt: skip
    assert StepLearner.from_json(texts[3]).seed == 10


@pytest.mark.parametrize(
    ("old", "new"),
    [('"version":1', '"version":2'), ('"q":"', '"q":"AAAAAAAAAAA='), ('"q":"', '"q":"AAAA'),
     ('"episodes":2', '"episodes":0'), ('"trajectory":[76', '"trajectory":[76,9999'), ('"alpha":0.9', '"alpha":0')],
)  # fmt: skip
def test_a_bad_state_is_refused_as_main_refuses_it(old, new):
    oracle = main_learner.StepLearner(PRESETS["env1"], seed=0, run=0, episodes=2)
    text = oracle.to_json()
    StepLearner.from_json(text)  # its head is known: the fast path must refuse it too
    bad = text.replace(old, new)
    assert bad != text
    with pytest.raises(Exception) as expected:
        main_learner.StepLearner.from_json(bad)
    with pytest.raises(type(expected.value)) as got:
        StepLearner.from_json(bad)
    # the same words, but for a cell past the grid: numpy's IndexError there, a list's here
    assert str(got.value) == str(expected.value) or isinstance(got.value, IndexError)


def test_a_state_with_escapes_in_its_q_text_or_the_q_table_last_is_read_as_main_reads_it():
    oracle = main_learner.StepLearner(PRESETS["env3"], seed=1, run=1, episodes=3)
    for _ in range(20):
        oracle.feedback(oracle.model_feedback(make_observer("Q-OBS-P")))
    text = oracle.to_json()
    StepLearner.from_json(text)
    q = json.loads(text)["q"]
    assert "/" in q
    escaped = text.replace(q, q.replace("/", "\\/"))  # JSON's optional escape of "/"
    q_last = text.replace(f',"q":"{q}"', "")[:-1] + f',"q":"{q}"}}'
    for variant in (escaped, q_last):
        assert variant != text
        same_state(StepLearner.from_json(variant), main_learner.StepLearner.from_json(variant))


def test_a_restored_learner_is_made_of_what_a_constructed_one_is():
    """from_json's fast path skips __init__: it must set every attribute __init__ sets."""
    learner = StepLearner(PRESETS["env1"], seed=2, run=0, episodes=2)
    text = learner.to_json()
    StepLearner.from_json(text)
    restored = StepLearner.from_json(text)
    assert sorted(vars(restored)) == sorted(vars(learner))
    # as main's from_state: the environment instance cached_environment keeps for that JSON
    assert restored.env is cached_environment(learner.env.to_dict()) and restored.params == learner.params


def test_the_snippets_and_outcomes_the_learner_builds_are_those_init_builds():
    learner = StepLearner(PRESETS["env1"], seed=2, run=0, episodes=2)
    snippet = learner.propose()
    assert snippet is not None
    built = Snippet(episode=snippet.episode, steps=snippet.steps, action=snippet.action,
                    indices=snippet.indices, env=snippet.env)  # fmt: skip
    assert snippet == built and hash(snippet) == hash(built) and repr(snippet) == repr(built)
    assert vars(snippet) == vars(built)
    outcome = learner.feedback(0.25)
    assert repr(outcome) == repr(type(outcome)(**vars(outcome))) and outcome.o_hat == 0.25


def test_a_learner_keeps_the_environment_and_parameters_it_was_given():
    first = Environment.from_dict(WALLED.to_dict())
    second = Environment.from_dict(WALLED.to_dict())
    assert first == second and first is not second
    StepLearner(first, seed=0, run=0, episodes=1)
    params = LearningParameters(alpha=0.5)
    learner = StepLearner(second, seed=0, run=0, episodes=1, params=params)
    assert learner.env is second and learner.params is params and learner.propose().env is second
    learner.params = LearningParameters(alpha=0.25)  # the step after follows the new rule
    oracle = main_learner.StepLearner(
        second, seed=0, run=0, episodes=1, params=LearningParameters(alpha=0.25)
    )
    one_step(learner, oracle, make_observer("Q-OBS-P"), np.random.default_rng(0))
    same_state(learner, oracle)


def test_restoring_at_every_step_of_a_long_episode_gives_q_obs_l_its_bits():
    """The running sums are replayed on restore: in a loop for short prefixes, with numpy's
    add.accumulate past 48 cells; Q-OBS-L's O-hat reads them."""
    observer = make_observer("Q-OBS-L")
    oracle = main_learner.StepLearner(PRESETS["env1"], seed=0, run=7, episodes=1)
    longest = 0
    while not oracle.done and oracle.step < 160:
        restored = StepLearner.from_json(oracle.to_json())
        assert bits(restored.model_feedback(observer)) == bits(oracle.model_feedback(observer)), oracle.step
        assert (bits(restored._p_sum), bits(restored._kp_sum)) == (bits(oracle._p_sum), bits(oracle._kp_sum))
        longest = max(longest, oracle.step)
        oracle.feedback(oracle.model_feedback(observer))
    assert longest > 100


class Drifting(Observer):
    """A custom observer whose table changes at every call: asked at every step, cell value first."""

    name = "drifting"

    def __init__(self) -> None:
        self.calls = 0

    def cell_table(self, tables: Any) -> np.ndarray:
        self.calls += 1
        return np.linspace(0.0, 1.0, tables.n_cells) * (self.calls % 7) / 7


@pytest.mark.parametrize("shaping", REWARD_SHAPINGS)
def test_a_custom_observer_is_asked_at_every_step_in_the_order_train_with_model_asks(shaping):
    params = params_for("walled", shaping)
    oracle = main_learner.StepLearner(WALLED, seed=3, run=1, episodes=5, params=params)
    observer, expected = Drifting(), []
    while not oracle.done:
        here = oracle.state_feedback(observer) if shaping == "potential" else None
        expected.append(oracle_step(oracle, oracle.model_feedback(observer), "model", here))
    fast, observer = StepLearner(WALLED, seed=3, run=1, episodes=5, params=params), Drifting()
    rows = [record_row(r) for r in fast.advance_with_model(observer)]
    assert rows == expected and fast.to_json() == oracle.to_json()


@pytest.mark.parametrize("shaping", REWARD_SHAPINGS)
@np.errstate(all="ignore")  # main's numpy warns of the NaNs
def test_nan_and_infinite_answers_leave_the_same_q_table_text_as_main(shaping):
    """Nothing stops a caller feeding NaN or inf: the tables then hold NaNs, with main's bits."""
    params = LearningParameters(shaping=shaping)
    fast = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=2, params=params)
    oracle = main_learner.StepLearner(PRESETS["env1"], seed=0, run=0, episodes=2, params=params)
    rng = np.random.default_rng(0)
    for _ in range(300):
        o_hat = float("nan") if rng.random() < 0.05 else float(rng.random())
        here = float("inf") if rng.random() < 0.02 else 0.5
        fast.feedback(o_hat, o_hat_here=here)
        oracle.feedback(o_hat, o_hat_here=here)
    assert np.isnan(fast.q).sum() > 10
    assert fast.to_json() == oracle.to_json() and rollout(fast) == rollout(oracle)
