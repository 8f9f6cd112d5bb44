"""The single learner's share of a participant's answer, main's learner against this one, side by side.

    python benchmarks/learner_step.py [--repeat 7]

"Before" is main 7bec31c's legibility/learner.py, kept verbatim as the test oracle
(tests/core/main_learner.py); "after" is legibility.learner. Both run the same steps of the
throughput benchmark's study (env1, 120 episodes, every step of every episode judged,
max_snippet_cells 20, fallback Q-OBS-P): every figure is the best of ``--repeat`` runs, in
microseconds of one thread's time.

* a fallback step: propose + model_feedback + feedback, per observer (the public API);
* a model stretch as the server records it: main's loop of _apply (propose, model_feedback,
  feedback, a row, greedy() at an episode's end) against advance_with_model;
* from_json + to_json of a run waiting for people (mid-episode, at most 20 cells), and of a
  simulated run stored 300 steps into its first episode;
* greedy() of a trained learner (it reaches the target) and of a fresh one (it cycles);
* ``--python-steps``: this learner's model steps in Python, not the compiled loop's ``stretch``
  (which takes a per-cell observer's steps between two judged ones when the extension is built);
* one answer: restore the waiting run, apply the person's O-hat, let the fallback observer
  answer up to the next snippet people judge, store the run; once mid-training, and on
  average over a run's first 100 answers (its early episodes are long, and every step past
  the 20th cell is the fallback observer's: what throughput.py's 15 s see) and over a whole
  120-episode run.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "core"))

import main_learner  # noqa: E402  (main's learner, the "before")

import legibility.learner  # noqa: E402
from legibility.environment import PRESETS  # noqa: E402
from legibility.learner import JudgedSteps, StepLearner  # noqa: E402
from legibility.observers import Observer, make_observer  # noqa: E402
from legibility.planning import is_readable_prefix  # noqa: E402

ENV = PRESETS["env1"]
EPISODES = 120
MAX_SNIPPET_CELLS = 20
#: What the server tells this learner's advance_with_model: ``judged`` as data.
JUDGED = JudgedSteps(ENV, max_snippet_cells=MAX_SNIPPET_CELLS)


def best(fn: Callable[[], Any], *, number: int, repeat: int) -> float:
    """Microseconds per call of ``fn``, the best of ``repeat`` runs of ``number`` calls (thread CPU time)."""
    times = []
    for _ in range(repeat):
        start = time.thread_time_ns()
        for _ in range(number):
            fn()
        times.append((time.thread_time_ns() - start) / number / 1000)
    return min(times)


def judged(snippet: Any) -> bool:
    """The study's stop: every step judged (every_steps 1) when people can read the prefix."""
    return is_readable_prefix(ENV, snippet.indices, max_snippet_cells=MAX_SNIPPET_CELLS)


def trained(cls: type, *, steps: int) -> Any:
    learner = cls(ENV, seed=1, run=0, episodes=10**6)
    observer = make_observer("Q-OBS-P")
    for _ in range(steps):
        learner.feedback(learner.model_feedback(observer))
    return learner


def main_apply(learner: Any, o_hat: float, rows: list[dict[str, Any]]) -> None:
    """server/runs/service.py _apply on main's learner: the step, its row, greedy() at an episode's end."""
    snippet = learner.propose()
    seq = learner.steps_trained
    outcome = learner.feedback(o_hat)
    rows.append({"seq": seq, "episode": snippet.episode, "step": snippet.steps, "o_hat": o_hat})
    if outcome.terminated or outcome.truncated:
        rows.append({"greedy": learner.greedy()})


def main_advance(learner: Any, fallback: Observer, *, max_steps: int | None = None) -> list[dict[str, Any]]:
    """_advance_human's loop on main's learner (max_steps: a stretch without people)."""
    rows: list[dict[str, Any]] = []
    while not learner.done and (max_steps is None or len(rows) < max_steps):
        snippet = learner.propose()
        if max_steps is None and judged(snippet):
            break
        main_apply(learner, learner.model_feedback(fallback), rows)
    return rows


def waiting_state(cls: type, *, trained_steps: int) -> str:
    """A run of the study waiting for people, after about ``trained_steps`` steps."""
    learner = trained(cls, steps=trained_steps)
    fallback = make_observer("Q-OBS-P")
    if cls is StepLearner:
        learner.advance_with_model(fallback, stop_at=JUDGED)
    else:
        main_advance(learner, fallback)
    text: str = learner.to_json()
    return text


def one_answer_before(text: str) -> tuple[str, bool]:
    learner = main_learner.StepLearner.from_json(text)
    rows: list[dict[str, Any]] = []
    main_apply(learner, 1.0, rows)
    main_advance(learner, make_observer("Q-OBS-P"))
    out: str = learner.to_json()
    return out, learner.done


def one_answer_after(text: str) -> tuple[str, bool]:
    learner = StepLearner.from_json(text)
    learner.feedback(1.0)
    learner.advance_with_model(make_observer("Q-OBS-P"), stop_at=JUDGED)
    return learner.to_json(), learner.done


def fallback_step(learner: Any, observer: Observer) -> Callable[[], None]:
    def step() -> None:
        learner.propose()
        learner.feedback(learner.model_feedback(observer))

    return step


def measure(repeat: int) -> list[tuple[str, float, float]]:
    lines = []
    for name in ("Q-OBS-P", "Q-OBS-D", "Q-OBS-L"):
        observer = make_observer(name)
        before, after = trained(main_learner.StepLearner, steps=3000), trained(StepLearner, steps=3000)
        lines.append((f"fallback step, {name}", best(fallback_step(before, observer), number=2000, repeat=repeat),
                      best(fallback_step(after, observer), number=2000, repeat=repeat)))  # fmt: skip
    fallback = make_observer("Q-OBS-P")
    before, after = trained(main_learner.StepLearner, steps=3000), trained(StepLearner, steps=3000)
    lines.append(("model stretch as recorded, per step",
                  best(lambda: main_advance(before, fallback, max_steps=500), number=4, repeat=repeat) / 500,
                  best(lambda: after.advance_with_model(fallback, max_steps=500), number=4, repeat=repeat) / 500))  # fmt: skip
    for label, make in (("waiting for people, mid-training", lambda cls: waiting_state(cls, trained_steps=30_000)),
                        ("a simulated run stored early, mid-episode", long_episode)):
        texts = [make(cls) for cls in (main_learner.StepLearner, StepLearner)]
        assert texts[0] == texts[1]
        text = texts[0]
        cells = len(StepLearner.from_json(text).trajectory)
        lines.append((f"from_json + to_json, {label} ({cells} cells)",
                      best(lambda text=text: main_learner.StepLearner.from_json(text).to_json(), number=500, repeat=repeat),
                      best(lambda text=text: StepLearner.from_json(text).to_json(), number=500, repeat=repeat)))  # fmt: skip
    for label, cls_steps in (("trained (reaches)", 30_000), ("fresh (cycles)", 0)):
        before, after = trained(main_learner.StepLearner, steps=cls_steps), trained(StepLearner, steps=cls_steps)
        assert before.greedy().cells == after.greedy().cells
        lines.append((f"greedy(), {label}, {len(after.greedy().cells)} cells",
                      best(before.greedy, number=300, repeat=repeat), best(after.greedy, number=300, repeat=repeat)))  # fmt: skip
    text = waiting_state(StepLearner, trained_steps=30_000)
    assert one_answer_before(text) == one_answer_after(text)
    lines.append(("one answer mid-training: restore, person's step, fallback steps, store",
                  best(lambda: one_answer_before(text), number=100, repeat=repeat),
                  best(lambda: one_answer_after(text), number=100, repeat=repeat)))  # fmt: skip
    return lines


def long_episode(cls: type, *, cells: int = 200) -> str:
    """A simulated run stored early on, ``cells`` cells into an episode (a fresh table wanders)."""
    learner, observer = cls(ENV, seed=1, run=3, episodes=10**6), make_observer("Q-OBS-P")
    while len(learner.trajectory) < cells:
        learner.feedback(learner.model_feedback(observer))
    text: str = learner.to_json()
    return text


def whole_run(answer: Callable[[str], tuple[str, bool]], *, limit: int | None) -> tuple[int, str]:
    """A run of the study from its first snippet, one answer at a time, to its end or ``limit``
    answers: how many, and the last state."""
    learner = StepLearner(ENV, seed=1, run=0, episodes=EPISODES)
    learner.advance_with_model(make_observer("Q-OBS-P"), stop_at=JUDGED)
    text, answers, done = learner.to_json(), 0, False
    while not done and (limit is None or answers < limit):
        (text, done), answers = answer(text), answers + 1
    return answers, text


def run_figures(*, limit: int | None) -> tuple[str, float, float]:
    """Per answer of a run (its first ``limit`` answers): the learner's time before and after."""
    times, results = [], []
    for answer in (one_answer_before, one_answer_after):
        start = time.thread_time_ns()
        results.append(whole_run(answer, limit=limit))
        times.append((time.thread_time_ns() - start) / results[-1][0] / 1000)
    assert results[0] == results[1]
    answers, last = results[0]
    fallback = (StepLearner.from_json(last).steps_trained - answers) / answers
    what = "a whole run" if limit is None else f"a run's first {limit}"
    return f"per answer, {what} ({answers} answers, {fallback:.1f} fallback steps each)", times[0], times[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--python-steps", action="store_true", help="no compiled stretch: every step in Python")
    args = parser.parse_args()
    compiled = not args.python_steps and legibility.learner._stretch_kernel() is not None
    if args.python_steps:
        legibility.learner._stretch_kernel = lambda: None  # type: ignore[assignment]
    print(f"this learner's model steps: {'the compiled stretch' if compiled else 'Python'}")
    print(f"env1, {EPISODES} episodes, every step judged, max_snippet_cells {MAX_SNIPPET_CELLS}, fallback Q-OBS-P")
    print(f"{'measure':<78} {'main (us)':>10} {'this (us)':>10} {'speed-up':>9}")
    runs = [run_figures(limit=100), run_figures(limit=None)]
    for label, before, after in [*measure(args.repeat), *runs]:
        print(f"{label:<78} {before:>10.2f} {after:>10.2f} {before / after:>8.1f}x")


if __name__ == "__main__":
    main()
