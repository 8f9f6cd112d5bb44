"""The paper's experiment protocol: configs, tidy per-session results, summaries."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import pandas as pd

from legibility.engines import Engine, SessionSpec, train_sessions
from legibility.environment import N_ACTIONS, Environment, get_preset
from legibility.frontier import frontier_legibility, shortest_length
from legibility.inference import check_known_goals
from legibility.observers import ALGORITHMS, ObserverName, make_observer
from legibility.parameters import LearningParameters, Shaping
from legibility.stats import compare_to_baseline

#: Columns of the per-session results DataFrame.
SESSION_COLUMNS = (
    "env", "algorithm", "session", "seed", "legibility", "reached", "trajectory",
    "trajectory_length", "steps_trained", "final_episode_length", "shaping", "shortest_length",
    "frontier_legibility", "frontier_gap",
)  # fmt: skip

#: Columns of the per-(env, algorithm) summary DataFrame.
SUMMARY_COLUMNS = (
    "env", "algorithm", "sessions", "successes", "success_rate", "mean_legibility", "sem",
    "median_legibility", "u_statistic", "p_value_vs_q_l", "p_holm_vs_q_l", "rank_biserial",
    "mean_length", "shortest_share", "mean_frontier_gap",
)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig(LearningParameters):
    """One cell of the paper's protocol: an algorithm trained in an environment.

    Everything is reproducible from this config: session ``i`` is run ``i`` of
    ``seed`` (the method (docs/method.md), "Randomness"). The learning parameters are the
    inherited fields, ``shaping`` among them (``"paper"``, the default, ``"cost"``,
    ``"potential"`` or ``"policy"``; see :class:`LearningParameters`), and
    ``observer_known_goals``, the goals the simulated observer knows.
    """

    env: str | Environment = "env1"
    """A preset name or an :class:`Environment`."""
    algorithm: str = ObserverName.Q_OBS_P
    """One of Q-L, Q-OBS-D, Q-OBS-P, Q-OBS-L."""
    sessions: int = 100
    """Independent learning sessions (runs)."""
    episodes: int = 120
    """Training episodes per session."""
    seed: int = 0
    """Root seed of every random number in the experiment."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm: unknown {self.algorithm!r}; choose from {', '.join(ALGORITHMS)}")
        if self.sessions < 1:
            raise ValueError("sessions: must be at least 1")
        if self.episodes < 1:
            raise ValueError("episodes: must be at least 1")
        if self.shaping == Shaping.POTENTIAL and self.algorithm == ObserverName.Q_OBS_L:
            raise ValueError(
                "shaping: 'potential' needs an observer whose O-hat is a function of the cell; "
                "Q-OBS-L's depends on the whole prefix"
            )
        check_known_goals(self.environment, self.observer_known_goals, name="observer_known_goals")

    @property
    def environment(self) -> Environment:
        return get_preset(self.env) if isinstance(self.env, str) else self.env

    @property
    def learning_parameters(self) -> LearningParameters:
        names = [f.name for f in fields(LearningParameters)]
        return LearningParameters(**{name: getattr(self, name) for name in names})


def run_experiments(
    configs: Sequence[ExperimentConfig],
    *,
    progress: Callable[[int], None] | None = None,
    engine: Engine = "auto",
) -> pd.DataFrame:
    """Train all sessions of all configs in one batch (one per kind: grids, planes' lattices);
    one row per session.

    ``engine`` picks the step loop of :func:`legibility.engines.train_sessions`
    (the results are the same bits either way).
    """
    specs: list[SessionSpec] = []
    labels: list[tuple[str, str, int, int]] = []
    for config in configs:
        env, params = config.environment, config.learning_parameters
        observer = make_observer(config.algorithm, sigma=config.sigma, known_goals=config.observer_known_goals)
        for session in range(config.sessions):
            specs.append(SessionSpec(env, observer, config.seed, session, config.episodes, params))
            labels.append((env.name, config.algorithm, session, config.seed))
    rows = []
    for i, (greedy, value, reached, steps, last) in enumerate(_train_by_kind(specs, progress=progress, engine=engine)):
        env = specs[i].env
        path = env.trajectory(greedy)  # [row, col] per point, or a lattice's [x, y]
        if env.n_actions == N_ACTIONS:
            standing: tuple[float, ...] = (len(path) - 1,
                                           *trajectory_standing(env, length=len(path) - 1, reached=reached, legibility=value))  # fmt: skip
        else:  # a plane's lattice (legibility.lattice, imported only where there is one: shapely)
            from legibility.lattice import Lattice, lattice_trajectory_standing

            assert isinstance(env, Lattice)
            standing = lattice_trajectory_standing(env, greedy, reached=reached)
        rows.append((*labels[i], value, reached, path, standing[0], steps, last, specs[i].params.shaping, *standing[1:]))
    return pd.DataFrame(rows, columns=list(SESSION_COLUMNS))


def _train_by_kind(
    specs: list[SessionSpec], *, progress: Callable[[int], None] | None, engine: Engine
) -> list[tuple[np.ndarray, float, bool, int, int]]:
    """Per spec, in order: (greedy rollout, its lambda, reached, steps trained, last episode's
    length). Grids train in one batch and planes' lattices (8 moves a cell) in another."""
    kinds: dict[int, list[int]] = {}
    for i, spec in enumerate(specs):
        kinds.setdefault(spec.env.n_actions, []).append(i)
    out: dict[int, tuple[np.ndarray, float, bool, int, int]] = {}
    for members in kinds.values():
        result = train_sessions([specs[i] for i in members], progress=progress, engine=engine)
        for j, i in enumerate(members):
            out[i] = (result.greedy[j], float(result.legibility[j]), bool(result.reached[j]),
                      int(result.steps_trained[j]), int(result.episode_lengths[j][-1]))  # fmt: skip
    return [out[i] for i in range(len(specs))]


def trajectory_standing(
    env: Environment, *, length: int, reached: bool, legibility: float
) -> tuple[int, float, float]:
    """Where a learned trajectory stands: (shortest length, the best lambda of any path of
    its own length, the gap to it); NaN for a trajectory that does not reach the target."""
    best = frontier_legibility(env, length) if reached else float("nan")
    return shortest_length(env), best, best - legibility


def summarize(sessions: pd.DataFrame, *, baseline: str = ObserverName.Q_L) -> pd.DataFrame:
    """Per (env, algorithm): success rate, mean and SEM of legibility over the
    successful sessions, and the Mann-Whitney U test against ``baseline``.

    Over the successful sessions too: the mean length of the learned
    trajectory, the share at the shortest length, and the mean gap to the
    frontier at each trajectory's own length (``legibility.frontier``). One
    call is one family of tests: summarise each shaping form on its own.
    """
    out = []
    standing = _standing(sessions[sessions["reached"]])
    no_standing = dict.fromkeys(("mean_length", "shortest_share", "mean_frontier_gap"), float("nan"))
    for env_name, frame in sessions.groupby("env", sort=False):
        samples = {
            alg: g.loc[g["reached"], "legibility"].to_numpy()
            for alg, g in frame.groupby("algorithm", sort=False)
        }
        tests = compare_to_baseline(samples, baseline=baseline)
        for alg, g in frame.groupby("algorithm", sort=False):
            test = tests.loc[alg] if alg in tests.index else None
            out.append(
                {
                    "env": env_name,
                    "algorithm": alg,
                    **_legibility_row(samples[alg], sessions=len(g), test=test),
                    **{k: float(v) for k, v in standing.get((env_name, alg), no_standing).items()},
                }
            )
    return pd.DataFrame(out, columns=list(SUMMARY_COLUMNS))


def _standing(ok_all: pd.DataFrame) -> dict[Any, dict[str, float]]:
    """Where the successful trajectories stand, for every (env, algorithm) in one groupby."""
    if "shortest_length" not in ok_all:  # sessions without their standing (legibility.frontier)
        ok_all = ok_all.assign(shortest_length=np.nan, frontier_gap=np.nan)
    standing: dict[Any, dict[str, float]] = (
        ok_all.assign(at_shortest=ok_all["trajectory_length"] == ok_all["shortest_length"])
        .groupby(["env", "algorithm"], sort=False)
        .agg(
            mean_length=("trajectory_length", "mean"),
            shortest_share=("at_shortest", "mean"),
            mean_frontier_gap=("frontier_gap", "mean"),
        )
        .to_dict("index")
    )
    return standing


def _legibility_row(x: np.ndarray, *, sessions: int, test: Any) -> dict[str, Any]:
    """Success, legibility over the successful sessions ``x``, and the test against the baseline."""
    nan = float("nan")
    return {
        "sessions": sessions,
        "successes": len(x),
        "success_rate": len(x) / sessions,
        "mean_legibility": float(np.mean(x)) if len(x) else nan,
        "sem": float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else nan,
        "median_legibility": float(np.median(x)) if len(x) else nan,
        "u_statistic": float(test["u_statistic"]) if test is not None else nan,
        "p_value_vs_q_l": float(test["p_value"]) if test is not None else nan,
        "p_holm_vs_q_l": float(test["p_holm"]) if test is not None else nan,
        "rank_biserial": float(test["rank_biserial"]) if test is not None else nan,
    }


def paper_protocol(
    envs: Sequence[str | Environment] | None = None,
    algorithms: Sequence[str] = ALGORITHMS,
    *,
    sessions: int = 100,
    episodes: int = 120,
    seed: int = 0,
    **parameters: Any,
) -> list[ExperimentConfig]:
    """The configs of the paper's experiments (every env x every algorithm); ``parameters`` are
    learning parameters, ``shaping="cost"`` among them."""
    envs = list(envs) if envs is not None else ["env1", "env2", "env3", "env4", "env5"]
    return [
        ExperimentConfig(
            env=env, algorithm=alg, sessions=sessions, episodes=episodes, seed=seed, **parameters
        )
        for env in envs
        for alg in algorithms
    ]
