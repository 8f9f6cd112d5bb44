"""The ``legibility`` command line (the method, docs/method.md).

The one place that imports legibility, server and analysis. Commands import their
heavier modules inside the function so that `legibility --help` and `legibility score`
start fast; none of those imports dodges a cycle.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections.abc import Callable, Iterable, Sequence
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from legibility.engines import Engine
from legibility.environment import PRESETS, Environment, IllegalPath, InvalidEnvironment, get_preset
from legibility.observers import ALGORITHMS, ObserverName
from legibility.parameters import SHAPINGS, Shaping, default_shaping
from server.errors import CliError

if TYPE_CHECKING:
    from legibility.inference import HasGoals
    from legibility.workspace import Workspace


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        return _json_safe(value.item())
    return value


def print_json(data: Any) -> None:
    print(json.dumps(_json_safe(data), indent=2))


def load_workspace_arg(name: str | None, file: str | None) -> Workspace[Any]:
    """The workspace of --env (a preset grid) or --env-file (a grid, or a plane by its kind)."""
    from legibility.workspace import GridWorkspace, load_workspace_file

    try:
        if file is not None:
            return load_workspace_file(file)
        assert name is not None
        return GridWorkspace(get_preset(name))
    except InvalidEnvironment as exc:  # the message names its field already ("env: ..." for a preset)
        raise CliError(f"{file}: {exc}" if file is not None else str(exc)) from None


def load_environment(name: str | None, file: str | None) -> Environment:
    """The grid of a command that works on grids only."""
    from legibility.workspace import GridWorkspace

    workspace = load_workspace_arg(name, file)
    if not isinstance(workspace, GridWorkspace):
        raise CliError(f"{file}: kind: a {workspace.kind}; this command works on grids (a plane: score, legible)")
    return workspace.env


def load_learning_environment(name: str | None, file: str | None, *, resolution: float | None) -> Environment:
    """Where the learners move: a grid, or a plane's lattice at ``--resolution`` (legibility.lattice).
    A resolution given with grids only is refused by ``_check_resolution``, once for all of them."""
    from legibility.workspace import GridWorkspace, learning_environment

    workspace = load_workspace_arg(name, file)
    if isinstance(workspace, GridWorkspace):
        return workspace.env
    try:
        return learning_environment(workspace, resolution=resolution)
    except InvalidEnvironment as exc:
        raise CliError(f"{file}: {exc}" if exc.field != "resolution" else f"--resolution: {exc.message}") from None


def lattices_of(envs: Sequence[Environment]) -> dict[str, dict[str, Any]]:
    """What a result says of each plane's lattice (by the plane's name): its resolution and size."""
    from legibility.environment import N_ACTIONS

    described = {}
    for env in envs:
        if env.n_actions != N_ACTIONS:
            from legibility.lattice import Lattice

            assert isinstance(env, Lattice)
            described[env.name] = env.describe()
    return described


def _check_resolution(resolution: float | None, envs: Sequence[Environment]) -> None:
    if resolution is not None and not lattices_of(envs):
        raise CliError("--resolution: the side of a plane's lattice cells; every environment here is a grid")


# ---------------------------------------------------------------- envs
def cmd_envs(args: argparse.Namespace) -> None:
    if args.json:
        print_json({"environments": [env.to_dict() for env in PRESETS.values()]})
        return
    for env in PRESETS.values():
        alternatives = ", ".join(str(list(g)) for i, g in enumerate(env.goals) if i != env.target)
        print(
            f"{env.name}  {env.rows}x{env.cols}  start {list(env.start)}  "
            f"target {list(env.goals[env.target])}  alternatives {alternatives}"
        )


def parse_known_goals(text: str | None, envs: Sequence[HasGoals], *, flag: str = "--known-goals") -> tuple[int, ...] | None:
    """``--known-goals 0,2``: goal indices, the target of every environment among them."""
    from legibility.inference import check_known_goals

    if text is None:
        return None
    try:
        known = tuple(int(part) for part in text.split(",") if part.strip() != "")
    except ValueError:
        raise CliError(f"{flag}: expected goal indices separated by commas, e.g. 0,2; got {text!r}") from None
    if not known:
        raise CliError(f"{flag}: expected at least one goal index (the target's)")
    for env in envs:
        try:
            check_known_goals(env, known, name=flag)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    return tuple(sorted(set(known)))


# ---------------------------------------------------------------- score
def cmd_score(args: argparse.Namespace) -> None:
    workspace = load_workspace_arg(args.env, args.env_file)
    known = None
    if args.known_goals is not None:
        known = parse_known_goals(args.known_goals, [workspace])
    try:
        raw = json.loads(args.path)
    except json.JSONDecodeError as exc:
        raise CliError(f"--path: not valid JSON ({exc.msg})") from None
    try:
        path = workspace.read_path(raw)
    except IllegalPath as exc:
        raise CliError(f"--path: {exc}") from None
    try:
        result = workspace.score(path, known_goals=known)
    except ValueError as exc:  # e.g. known goals whose prior weights sum to 0
        raise CliError(f"--known-goals: {exc}".replace("known_goals: ", "")) from None
    if args.json:
        print_json(result)
        return
    if workspace.kind == "grid":
        _print_grid_score(result)
    else:
        _print_plane_score(workspace.name, path=path, result=result)


def _print_grid_score(result: dict[str, Any]) -> None:
    print(f"{result['env']}: legibility {result['legibility']:.4f} over {result['length']} steps")
    print(" t  cell     P(g*|prefix)")
    for t, (cell, p) in enumerate(zip(result["path"], result["target_probability"], strict=True)):
        print(f"{t:2d}  {cell!s:8} {p:.4f}")


def _print_plane_score(name: str, *, path: Any, result: dict[str, Any]) -> None:
    print(f"{name}: legibility {result['legibility']:.4f} over length {result['length']:.4f}")
    print(" i  point                P(g*|prefix)")
    for i, (point, p) in enumerate(zip(path.points, result["target_probability"], strict=True)):
        print(f"{i:2d}  {'[' + ', '.join(f'{v:g}' for v in point) + ']':20} {p:.4f}")


# --------------------------------------------------------------- legible
def cmd_legible(args: argparse.Namespace) -> None:
    from legibility.plane import Plane
    from legibility.plane_optimise import MAX_SLACK, MAX_WAYPOINTS, most_legible_path

    if not 0 <= args.slack <= MAX_SLACK:
        raise CliError(f"--slack: must be between 0 and {MAX_SLACK:g} (the length budget is (1 + s) x the shortest)")
    if not 1 <= args.waypoints <= MAX_WAYPOINTS:
        raise CliError(f"--waypoints: must be between 1 and {MAX_WAYPOINTS}")
    workspace = load_workspace_arg(None, args.env_file)
    if not isinstance(workspace, Plane):
        raise CliError(
            f"{args.env_file}: kind: legible needs a plane (on a grid, frontier gives the most legible path of each length)"
        )
    result = most_legible_path(workspace, slack=args.slack, waypoints=args.waypoints, seed=args.seed)
    if args.json:
        print_json(result.to_dict())
        return
    print(
        f"{workspace.name}: legibility {result.legibility:.4f} over length {result.length:.4f} "
        f"(shortest {result.shortest_length:.4f}, legibility {result.shortest_legibility:.4f})"
    )
    print("path " + " ".join("[" + ", ".join(f"{v:.4f}" for v in p) + "]" for p in result.path.points))


# ------------------------------------------------------------- frontier
#: Lengths past the shortest that `frontier` computes at most (its work grows with the square).
MAX_FRONTIER_EXTRA = 200
#: On a plane's lattice: steps h past the shortest (each mix of moves is its own programme).
MAX_LATTICE_FRONTIER_EXTRA = 20


def cmd_frontier(args: argparse.Namespace) -> None:
    from legibility.frontier import frontier

    if not 0 <= args.extra <= MAX_FRONTIER_EXTRA:
        raise CliError(f"--extra: must be between 0 and {MAX_FRONTIER_EXTRA} (lengths past the shortest)")
    env = load_learning_environment(args.env, args.env_file, resolution=args.resolution)
    _check_resolution(args.resolution, [env])
    if lattices_of([env]):
        if args.extra > MAX_LATTICE_FRONTIER_EXTRA:
            raise CliError(f"--extra: on a plane's lattice at most {MAX_LATTICE_FRONTIER_EXTRA} (steps past the shortest)")
        _lattice_frontier(env, extra=args.extra, as_json=args.json)
        return
    points = frontier(env, extra=args.extra)
    if args.json:
        print_json({"env": env.name, "frontier": [p.to_dict() for p in points]})
        return
    print(f"{env.name}: the most legible path of each length (first reaching the target at its end)")
    print(" T  legibility  path")
    for p in points:
        value = f"{p.legibility:.4f}" if p.legibility is not None else "   –  "
        path = " ".join(str(list(c)) for c in p.path) if p.path is not None else "no such path"
        print(f"{p.length:2d}  {value}      {path}")


def _lattice_frontier(env: Environment, *, extra: int, as_json: bool) -> None:
    """`frontier` on a plane: over its lattice's paths, by length (each mix of straight and diagonal moves)."""
    from legibility.lattice import Lattice, lattice_frontier

    assert isinstance(env, Lattice)
    points = lattice_frontier(env, extra=extra)
    if as_json:
        print_json({"env": env.name, "lattice": env.describe(), "frontier": [p.to_dict(env) for p in points]})
        return
    print(f"{env.name}: the most legible lattice path of each length (resolution {env.resolution:g}, "
          f"{env.rows} x {env.cols} cells; first reaching the target at its end)")  # fmt: skip
    print(" length  moves (straight + diagonal)  legibility  path")
    for p in points:
        path = " ".join("[" + ", ".join(f"{v:g}" for v in q) + "]" for q in env.points(p.path))
        print(f"{p.length:7.3f}  {p.straight:2d} + {p.diagonal:2d}                      {p.legibility:.4f}      {path}")


# ------------------------------------------------------------- simulate
SWEEPABLE = ("alpha", "gamma", "epsilon", "beta1", "beta2", "sigma", "consistency", "temperature")


def _experiment_configs(args: argparse.Namespace) -> tuple[list[Any], list[Environment], list[str]]:
    from legibility.experiment import ExperimentConfig

    envs: list[Environment] = []
    for name in args.env or []:
        if name == "all":
            envs.extend(PRESETS.values())
        else:
            envs.append(load_environment(name, None))
    envs.extend(load_learning_environment(None, f, resolution=args.resolution) for f in args.env_file or [])
    if not envs:
        raise CliError("give --env NAME|all or --env-file FILE")
    _check_resolution(args.resolution, envs)
    names = [e.name for e in envs]
    if len(set(names)) != len(names):
        raise CliError(f"--env: an environment name appears twice ({', '.join(names)})")
    algorithms = _algorithms(args.algorithm)
    swept: dict[str, list[Any]] = {
        name: values for name in SWEEPABLE if (values := getattr(args, name)) is not None
    }
    if args.shaping is not None:
        swept = {"shaping": list(dict.fromkeys(args.shaping)), **swept}
    grid = [dict(zip(swept, combo, strict=True)) for combo in itertools.product(*swept.values())]
    known = parse_known_goals(args.known_goals, envs)
    extra: dict[str, Any] = {} if known is None else {"observer_known_goals": known}
    configs = []
    try:
        for params in grid:
            for env in envs:
                for alg in algorithms:
                    # no --shaping: each algorithm its best measured form (make reproduce names the paper's)
                    form: dict[str, Any] = {} if "shaping" in params else {"shaping": default_shaping(alg)}
                    configs.append(
                        ExperimentConfig(
                            env=env,
                            algorithm=alg,
                            sessions=args.sessions,
                            episodes=args.episodes,
                            seed=args.seed,
                            max_steps=args.max_steps,
                            **params,
                            **extra,
                            **form,
                        )
                    )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return configs, envs, list(swept)


#: The columns `legibility simulate` prints (the swept parameters follow the algorithm).
_PRINTED = ("sessions", "successes", "mean_legibility", "sem", "p_value_vs_q_l", "mean_length",
            "shortest_share", "mean_frontier_gap")  # fmt: skip


def cmd_simulate(args: argparse.Namespace) -> None:
    if args.sessions < 1 or args.episodes < 1:
        raise CliError("--sessions and --episodes must be at least 1")
    configs, envs, swept = _experiment_configs(args)
    lattices = lattices_of(envs)
    for flag, given in (("--db", args.db), ("--figures", args.figures)):
        if lattices and given:
            raise CliError(f"{flag}: grids only so far (a plane's lattice: --json or --out)")
    show_progress = not args.json and sys.stderr.isatty()  # bars on a terminal only
    sessions = _run_sessions(configs, engine=args.engine, show_progress=show_progress)
    # One summary (and one family of Mann-Whitney tests) per parameter setting.
    for name in swept:
        sessions[name] = [getattr(c, name) for c in configs for _ in range(c.sessions)]
    summary = _summarize_settings(sessions, swept)
    if "shaping" not in swept:  # each algorithm's own default form: every row names it
        forms = sessions.groupby(["env", "algorithm"], sort=False)["shaping"].first()
        summary["shaping"] = [forms[key] for key in zip(summary["env"], summary["algorithm"], strict=True)]
    summary.insert(2, "shaping", summary.pop("shaping"))  # next to the algorithm, swept or not
    if args.db:
        from server.runs.simulated import store_simulation

        slugs = store_simulation(args.db, configs=configs, sessions=sessions, prefix=args.db_prefix)
        summary.attrs["studies"] = slugs
    if args.out:
        _write_results(Path(args.out), summary=summary, sessions=sessions, lattices=lattices)
    if args.figures:
        _write_figures(Path(args.figures), envs, sessions=sessions, summary=summary, swept=swept,
                       show_progress=show_progress)  # fmt: skip
    if args.json:
        print_json(
            {
                "results": summary.to_dict("records"),
                **({"lattices": lattices} if lattices else {}),
                **({"studies": summary.attrs["studies"]} if args.db else {}),
            }
        )
        return
    for name, lattice in lattices.items():
        print(f"{name}: a plane, learned on its lattice of resolution {lattice['resolution']:g} "
              f"({lattice['rows']} x {lattice['cols']} cells, 8 moves); lengths are the paths' own")  # fmt: skip
    columns = ["env", "algorithm", "shaping", *(name for name in swept if name != "shaping"), *_PRINTED]
    print(summary[columns].to_string(index=False, float_format=lambda v: f"{v:.4g}"))


def _run_sessions(configs: list[Any], *, engine: Engine, show_progress: bool) -> Any:
    """Every session of every configuration (a progress bar on a terminal)."""
    from legibility.experiment import run_experiments

    bar = None
    if show_progress:
        from tqdm import tqdm

        total = sum(c.sessions for c in configs)
        bar = tqdm(desc=f"{total} sessions", unit=" steps", unit_scale=True, file=sys.stderr)
    try:
        # `is not None`: a tqdm without a total refuses bool()
        sessions = run_experiments(configs, progress=bar.update if bar is not None else None, engine=engine)
    except ValueError as exc:  # --engine compiled where the extension is not built
        raise CliError(str(exc)) from None
    if bar is not None:
        bar.close()
    return sessions


def _summarize_settings(sessions: Any, swept: list[str]) -> Any:
    """One summary per setting of the swept parameters, each tagged with its values."""
    import pandas as pd

    from legibility.experiment import summarize

    if not swept:
        return summarize(sessions)
    parts = []
    for values, frame in sessions.groupby(swept, sort=False):
        summary = summarize(frame)
        for name, value in zip(swept, values if isinstance(values, tuple) else (values,), strict=True):
            summary[name] = value
        parts.append(summary)
    return pd.concat(parts, ignore_index=True)


def _write_results(out: Path, *, summary: Any, sessions: Any, lattices: dict[str, Any] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    summary.to_csv(out / "summary.csv", index=False)
    extra = {"lattices": lattices} if lattices else {}
    (out / "summary.json").write_text(json.dumps(_json_safe({"results": summary.to_dict("records"), **extra}), indent=2))
    sessions.assign(trajectory=sessions["trajectory"].map(json.dumps)).to_csv(out / "sessions.csv", index=False)


def _write_figure(draw: Callable[[], Any], path: str) -> None:
    """``draw()``'s figure saved as ``path`` (PNG and SVG) and closed."""
    import matplotlib.pyplot as plt

    from analysis.figures import save_figure

    fig = draw()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)


# ------------------------------------------------------------ robustness
def _trained_strategies(
    args: argparse.Namespace, env: Environment, *, algorithms: list[str], shapings: list[Shaping] | None,
    extra: dict[str, Any],
) -> tuple[dict[str, list[Any]], dict[str, Shaping]]:
    """robustness: each strategy's learned trajectories that reach the target, and its form, by
    its name (``shapings`` None: each algorithm its default form)."""
    from legibility.experiment import ExperimentConfig

    # every goal known, then each --train-known-goals set (the observer learners only: Q-L has no observer)
    trainings = [None, *(parse_known_goals(text, [env], flag="--train-known-goals") for text in args.train_known_goals)]
    strategies: dict[str, list[Any]] = {}
    forms: dict[str, Shaping] = {}
    given: list[Shaping | None] = list(shapings) if shapings else [None]
    for known in trainings:
        try:
            configs = [
                ExperimentConfig(env=env, algorithm=alg, sessions=args.sessions, episodes=args.episodes,
                                 seed=args.seed, shaping=shaping or default_shaping(alg), observer_known_goals=known,
                                 **extra)
                for shaping in given
                for alg in algorithms
                if known is None or alg != "Q-L"
            ]  # fmt: skip
        except ValueError as exc:
            raise CliError(str(exc)) from None
        sessions = _run_sessions(configs, engine=args.engine, show_progress=False)
        for config in configs:
            name = config.algorithm if len(given) == 1 else f"{config.algorithm} {config.shaping}"
            name += "" if known is None else f" knows {','.join(map(str, known))}"
            ok = sessions[(sessions["algorithm"] == config.algorithm) & (sessions["shaping"] == config.shaping)
                          & sessions["reached"]]  # fmt: skip
            strategies[name] = [_trajectory_cells(env, path) for path in ok["trajectory"]]
            forms[name] = config.shaping
    return strategies, forms


def _trajectory_cells(env: Environment, path: Sequence[Sequence[float]]) -> list[tuple[int, int]]:
    """A learned trajectory's cells: a grid's [row, col] as they are, a lattice's points [x, y]
    (its cells' centres) back to their cells."""
    if not lattices_of([env]):
        return [(int(r), int(c)) for r, c in path]
    from legibility.lattice import Lattice

    assert isinstance(env, Lattice)
    return [env.nearest_cell((float(x), float(y))) for x, y in path]


def _frontier_path(env: Environment) -> list[tuple[int, int]]:
    """robustness's reference: the most legible shortest path (on a lattice, of the shortest
    lattice path's mix of straight and diagonal moves)."""
    from legibility.frontier import best_path, shortest_length

    if not lattices_of([env]):
        path = best_path(env, shortest_length(env)).path
        assert path is not None  # a valid environment's target is reachable
        return list(path)
    from legibility.lattice import Lattice, best_lattice_path, move_counts, shortest_lattice_path

    assert isinstance(env, Lattice)
    best = best_lattice_path(env, *move_counts(env, shortest_lattice_path(env)))
    assert best is not None  # the shortest path's own mix has a path: that one
    return [env.cell(i) for i in best.path]


def cmd_robustness(args: argparse.Namespace) -> None:
    from legibility.robustness import partial_observers, robustness

    if args.sessions < 1 or args.episodes < 1:
        raise CliError("--sessions and --episodes must be at least 1")
    env = load_learning_environment(args.env, args.env_file, resolution=args.resolution)
    _check_resolution(args.resolution, [env])
    lattices = lattices_of([env])
    algorithms = _algorithms(args.algorithm)
    shapings = None if args.shaping is None else [Shaping(s) for s in dict.fromkeys(args.shaping)]
    extra: dict[str, Any] = {name: value for name in ("consistency", "temperature")
                             if (value := getattr(args, name)) is not None}  # fmt: skip
    strategies, forms = _trained_strategies(args, env, algorithms=algorithms, shapings=shapings, extra=extra)
    strategies["frontier"] = [_frontier_path(env)]
    observers = partial_observers(env)
    results = robustness(env, strategies, observers)
    report = {
        "env": env.name,
        "observers": [list(k) for k in observers],
        "sessions": args.sessions,
        # each learned strategy's form (the frontier's is none)
        "strategies": [{**r.to_dict(), "shaping": forms.get(r.strategy)} for r in results],
        **({"lattice": lattices[env.name]} if lattices else {}),
    }
    if args.figure:
        from analysis.figures import robustness_figure

        _write_figure(lambda: robustness_figure(report), args.figure)
    if args.json:
        print_json(report)
        return
    for lattice in lattices.values():
        print(f"{env.name}: a plane, learned on its lattice of resolution {lattice['resolution']:g} "
              f"({lattice['rows']} x {lattice['cols']} cells, 8 moves); lambda by the plane's own model")  # fmt: skip
    print(f"{env.name}: mean lambda to each observer (known goals), {args.sessions} sessions per strategy")
    header = "  ".join(f"{','.join(map(str, k)):>8}" for k in observers)
    print(f"{'strategy':<26} {'form':<9} {'n':>4}  {header}  {'mean':>6}  {'worst':>6}")
    for r in results:
        cells = "  ".join(f"{v:8.3f}" for v in r.by_observer)
        form = forms.get(r.strategy) or "-"
        print(f"{r.strategy:<26} {form:<9} {r.trajectories:>4}  {cells}  {r.mean:6.3f}  {r.worst:6.3f}")


def _algorithms(names: Sequence[str]) -> list[str]:
    algorithms: list[str] = []
    for name in names:
        if name == "all":
            algorithms.extend(ALGORITHMS)
        elif name in ALGORITHMS:
            algorithms.append(name)
        else:
            raise CliError(f"--algorithm: unknown {name!r}; choose from {', '.join(ALGORITHMS)} or all")
    return list(dict.fromkeys(algorithms))


# ---------------------------------------------------------------- plan
def _plan_json(plan: Any) -> dict[str, Any]:
    from dataclasses import asdict

    return {
        "env": plan.env,
        "population": asdict(plan.population),
        "runs": plan.runs,
        "episodes": plan.episodes,
        "target_legibility": plan.target_legibility,
        "baseline": asdict(plan.baseline),
        "strategies": [asdict(s) for s in plan.strategies],
    }


def _check_plan_arguments(args: argparse.Namespace) -> None:
    from legibility.human_model import MAX_RATIONALITY

    checks = {
        "--runs": args.runs >= 1, "--episodes": args.episodes >= 1, "--budget": args.budget >= 1,
        "--round-guesses": args.round_guesses >= 1, "--guesses-per-query": args.guesses_per_query >= 1,
        "--max-snippet-cells": args.max_snippet_cells >= 2, "--lapse": 0 <= args.lapse <= 1,
        "--rationality": 0 <= args.rationality <= MAX_RATIONALITY,
        "--nearest-share": 0 <= args.nearest_share <= 1,
        "--target": args.target is None or 0 <= args.target <= 1,
        "--tasks-per-participant": args.tasks_per_participant >= 1,
        "--every-step-budgets": all(b >= 0 for b in args.every_step_budgets or []),
    }  # fmt: skip
    for flag, ok in checks.items():
        if not ok:
            raise CliError(f"{flag}: out of range")


def cmd_plan(args: argparse.Namespace) -> None:
    from legibility.parameters import LearningParameters
    from legibility.planning import LearnedStrategy, Population, plan_study

    env = load_learning_environment(args.env, args.env_file, resolution=args.resolution)
    _check_resolution(args.resolution, [env])
    lattices = lattices_of([env])
    budgets = [1000, 10000] if args.every_step_budgets is None else args.every_step_budgets
    try:
        population = Population(
            kind=args.population, rationality=args.rationality, lapse=args.lapse, nearest_share=args.nearest_share
        )
        strategy = LearnedStrategy(
            guess_budget=args.budget, round_guesses=args.round_guesses, guesses_per_query=args.guesses_per_query,
            max_snippet_cells=args.max_snippet_cells, fallback_observer=args.fallback,
        )  # fmt: skip
        _check_plan_arguments(args)
        plan = plan_study(
            env, population, strategy=strategy, every_step_budgets=budgets, runs=args.runs,
            episodes=args.episodes, seed=args.seed, target_legibility=args.target,
            tasks_per_participant=args.tasks_per_participant, params=LearningParameters(shaping=args.shaping),
        )  # fmt: skip
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.figure:
        from analysis.figures import plan_figure

        _write_figure(lambda: plan_figure(plan), args.figure)
    if args.json:
        print_json({**_plan_json(plan), "shaping": args.shaping, **({"lattice": lattices[plan.env]} if lattices else {})})
        return
    for name, lattice in lattices.items():
        print(f"{name}: a plane, learned on its lattice of resolution {lattice['resolution']:g} "
              f"({lattice['rows']} x {lattice['cols']} cells, 8 moves)")  # fmt: skip
    print(f"{plan.env}: {plan.runs} runs x {plan.episodes} episodes, the {args.shaping} form; "
          f"target mean λ {plan.target_legibility:.3f}")
    for curve in plan.strategies:
        reach = (
            f"target at {curve.guesses_to_target} guesses ({curve.participants_to_target} participants)"
            if curve.guesses_to_target is not None
            else "target not reached"
        )
        print(f"  {curve.strategy}: {reach}")
        for point in curve.curve:
            print(f"    {point.guesses:>8} guesses  success {point.success_rate:.2f}  mean λ {point.mean_legibility:.3f}")


def _write_figures(
    out: Path, envs: list[Environment], *, sessions: Any, summary: Any, swept: list[str], show_progress: bool = False
) -> None:
    """The paper's figures (per parameter setting, in its own directory when there are several)
    and the frontier figure of every environment (one panel per shaping form); a bar over
    the figures on stderr when ``show_progress``."""
    from tqdm import tqdm

    from analysis.figures import write_frontier_figures, write_paper_figures

    settings = sessions.groupby(swept, sort=False).ngroups if swept else 1
    total = settings * (len(envs) + 1) + len(envs)  # per setting: trajectories per env and the bars
    bar = tqdm(total=total, desc="figures", unit=" figure", file=sys.stderr, disable=not show_progress)
    if swept:
        for values, frame in sessions.groupby(swept, sort=False):
            values = values if isinstance(values, tuple) else (values,)
            setting = dict(zip(swept, values, strict=True))
            part = summary
            for name, value in setting.items():
                part = part[part[name] == value]
            write_paper_figures(out / "_".join(f"{k}-{v}" for k, v in setting.items()), envs, frame, part,
                                progress=bar)  # fmt: skip
    else:
        write_paper_figures(out, envs, sessions, summary, progress=bar)
    write_frontier_figures(out, envs, sessions, progress=bar)
    bar.close()


# ---------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (``--help`` still shows the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _values(names: Iterable[StrEnum]) -> list[str]:
    # argparse names a wrong choice by the choices' repr: plain strings, not <Shaping.PAPER: 'paper'>
    return [str(name.value) for name in names]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="legibility", description="Legible trajectories with simulated and human observers."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_environment_commands(sub)
    _add_simulate(sub)
    _add_robustness(sub)
    _add_plan(sub)
    from cli.commands import register_server_commands

    register_server_commands(sub)
    return parser


def _add_environment_choice(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--env", help="a preset name")
    where.add_argument("--env-file", help="a JSON environment file")


def _add_environment_commands(sub: argparse._SubParsersAction[_Parser]) -> None:
    """envs, score, legible and frontier: an environment, a path's legibility, the most legible paths."""
    p = sub.add_parser("envs", help="list the preset environments")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("score", help="legibility and P(g*|prefix) of a path")
    _add_environment_choice(p)
    p.add_argument("--path", required=True,
                   help="JSON list from the start: cells [row, col] on a grid, points [x, y] or timed [x, y, t] on a plane")  # fmt: skip
    p.add_argument("--known-goals", help="score for an observer who knows these goals only (indices, e.g. 0,2; "
                   "the target among them)")  # fmt: skip
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("legible", help="the most legible path on a plane within a length budget")
    p.add_argument("--env-file", required=True, help="a JSON plane file (kind: plane)")
    p.add_argument("--slack", type=float, required=True, help="length budget: (1 + s) x the shortest")
    p.add_argument("--waypoints", type=int, default=6, help="free interior waypoints")
    p.add_argument("--seed", type=int, default=0, help="seed of the optimiser's restarts")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_legible)

    p = sub.add_parser("frontier", help="the most legible path of each length (exact)")
    _add_environment_choice(p)
    p.add_argument("--extra", type=int, default=6, help="lengths from the shortest to the shortest + K (steps)")
    _add_resolution(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_frontier)


def _add_resolution(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resolution", type=float,
                   help="on a plane: the side of its lattice's cells (default: the longer side / 16)")  # fmt: skip


def _add_simulate(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser("simulate", help="the paper protocol with simulated observers")
    p.add_argument("--env", nargs="+", help="preset names, or all")
    p.add_argument("--env-file", nargs="+", help="JSON environment files (grids, or planes: learned on a lattice)")
    _add_resolution(p)
    p.add_argument("--algorithm", nargs="+", default=["all"], help=f"{', '.join(ALGORITHMS)} or all")
    p.add_argument("--sessions", type=int, default=100)
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=1000, help="truncate an episode after this many steps")
    for name in SWEEPABLE:
        p.add_argument(f"--{name}", type=float, nargs="+", help=f"{name} (several values sweep)")
    p.add_argument(
        "--shaping",
        nargs="+",
        choices=_values(SHAPINGS),
        help="shaped reward: paper r + beta*O-hat (the paper's), cost r - beta*(1 - O-hat), potential "
        "r + gamma*Phi(s') - Phi(s) with Phi = beta*O-hat(s), or policy (Advise: the observer's labels shape a "
        "Boltzmann action choice, --consistency C, --temperature tau) (several values: one summary per form; "
        "default: each algorithm its best measured form, policy for the observer learners, paper for Q-L)",
    )
    p.add_argument("--known-goals", help="the simulated observers know these goals only (indices, e.g. 0,2; "
                   "the target among them)")  # fmt: skip
    p.add_argument(
        "--engine",
        choices=["auto", "compiled", "numpy"],
        default="auto",
        help="step loop of the batched learner: compiled C, portable numpy, or auto (same results)",
    )
    p.add_argument("--db", help="also store runs and results in this database (SQLAlchemy URL)")
    p.add_argument("--db-prefix", help="slug prefix of the stored studies (default: simulation-<time>)")
    p.add_argument("--out", help="write summary.csv, summary.json and sessions.csv here")
    p.add_argument("--figures", help="write the paper's figures (PNG) here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)


def _add_robustness(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser("robustness", help="lambda of learned trajectories to observers who know only some goals")
    _add_environment_choice(p)
    _add_resolution(p)
    p.add_argument("--algorithm", nargs="+", default=["all"], help=f"{', '.join(ALGORITHMS)} or all")
    p.add_argument("--sessions", type=int, default=100)
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shaping", nargs="+", choices=_values(SHAPINGS),
                   help="the learners' form (default: each algorithm its best measured, policy for the observer "
                   "learners, paper for Q-L; several: one strategy per algorithm and form)")  # fmt: skip
    p.add_argument("--consistency", type=float, help="C of policy shaping")
    p.add_argument("--temperature", type=float, help="tau of policy shaping's Boltzmann policy")
    p.add_argument("--train-known-goals", nargs="+", default=[], metavar="GOALS",
                   help="also train each observer learner with an observer who knows only these goals (sets such "
                   "as 0,1 0,2; the target among them): strategies named '<algorithm> knows 0,1'")  # fmt: skip
    p.add_argument("--engine", choices=["auto", "compiled", "numpy"], default="auto")
    p.add_argument("--figure", help="draw it here, as PNG and SVG (the suffix is replaced)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_robustness)


def _add_plan(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser("plan", help="a learning study design against a simulated population, offline")
    _add_environment_choice(p)
    p.add_argument("--population", choices=["design", "nearest", "mixture"], default="design",
                   help="how the simulated people read the agent")  # fmt: skip
    p.add_argument("--rationality", type=float, default=1.0, help="rationality of design readers")
    p.add_argument("--lapse", type=float, default=0.0, help="lapse rate of design readers")
    p.add_argument("--nearest-share", type=float, default=0.5, help="share of nearest-goal readers in a mixture")
    _add_resolution(p)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=1000, help="guess budget of the learned strategy")
    p.add_argument("--round-guesses", type=int, default=100, help="guesses per round before a refit")
    p.add_argument("--guesses-per-query", type=int, default=4, help="people asked about each chosen prefix")
    p.add_argument("--max-snippet-cells", type=int, default=20)
    p.add_argument("--fallback", choices=_values(ALGORITHMS), default=ObserverName.Q_OBS_P.value, help="observer before any guess")
    p.add_argument("--every-step-budgets", type=int, nargs="+",
                   help="guess budgets at which to evaluate the per-step strategy (default 1000 10000)")  # fmt: skip
    p.add_argument("--target", type=float, help="mean λ to reach (default: the best the learned strategy reaches on its budget, less 0.02)")
    p.add_argument("--shaping", choices=_values((Shaping.PAPER, Shaping.COST)), default=default_shaping(ObserverName.HUMAN).value,
                   help="the shaped reward of the learners (default: a human condition's best measured form; potential needs a per-cell O-hat, which people's per-step guesses are not)")  # fmt: skip
    p.add_argument("--tasks-per-participant", type=int, default=20)
    p.add_argument("--figure", help="draw the curves here, as PNG and SVG (the suffix is replaced)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except CliError as exc:
        print(f"legibility {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
