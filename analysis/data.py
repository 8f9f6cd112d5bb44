"""Tidy data of a study, joined with what each model observer says of every snippet.

``load_study(url, slug)`` reads the database the server writes (SQLite file or
any SQLAlchemy URL) and returns a :class:`StudyData` of DataFrames with the
fixed columns below; ``read_export(path)`` reads the same study from its export
(the dashboard's zip, or the folder ``legibility export`` writes).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import ValidationError
from sqlalchemy import select

from legibility.environment import Environment
from legibility.inference import known_environment, softmax
from legibility.observers import GOAL_MODELS, goal_utilities
from legibility.parameters import LearningParameters
from server.db import Database, require_database
from server.export.service import TABLES, export_tables, from_csv
from server.models import Study
from server.studies.configs_schema import parse_study_config, study_config

#: Model observers whose goal distributions are joined to every guess.
MODELS = GOAL_MODELS

#: One row per guess.
GUESS_COLUMNS = (
    "participant", "snippet", "label", "run", "condition", "kind", "mode", "prefix_length", "trajectory_length",
    "chosen_goal", "target_goal", "correct", "confidence", "response_time_ms", "practice", "attention", "counted",
    "stop_step", "n_goals", "p_target_Q-OBS-P", "p_target_Q-OBS-D", "legibility_Q-OBS-L", "excluded", "prefix",
    "shown_goals",
)  # fmt: skip
#: One row per learned trajectory (the final greedy rollout of a run).
TRAJECTORY_COLUMNS = (
    "condition", "observer", "shaping", "run", "legibility", "reached", "trajectory", "steps_trained",
    "human_feedback", "model_feedback", "human_share", "withdrawn_updates",
)  # fmt: skip


@dataclass
class StudyData:
    slug: str
    kind: str
    env: Environment
    sigma: float
    """The study's Q-OBS-D sigma (its learning parameters; the method's 0.3 if it has none)."""
    guesses: pd.DataFrame
    """GUESS_COLUMNS, plus ``features_<model>``: per goal, the model's utility u_g
    (:func:`legibility.observers.goal_utilities`). ``excluded``: the participant
    was excluded by the attention checks; ``prefix``: the cells shown, as JSON."""
    trajectories: pd.DataFrame
    episodes: pd.DataFrame
    """The exported episodes table (greedy legibility after each episode)."""
    paths: dict[str, list[list[int]]]
    """Judgement studies: the whole trajectory behind each label."""


@dataclass
class StoredStudy:
    """A study as the database holds it: its config (as stored, and validated) and its export."""

    slug: str
    kind: str
    raw_config: dict[str, Any]
    config: Any
    """``server.studies.configs_schema.study_config``'s."""
    tables: dict[str, pd.DataFrame]
    """``export_tables`` without pilots."""

    @property
    def on_a_plane(self) -> bool:
        environment = self.raw_config.get("environment")
        return isinstance(environment, dict) and environment.get("kind") == "plane"


def read_study(url: str, slug: str) -> StoredStudy:
    """One read-only transaction: the study's config and its export tables (pilots left out)."""
    require_database(url)
    db = Database(url)
    try:
        with db.read() as session:
            study = session.scalars(select(Study).where(Study.slug == slug)).one()
            return StoredStudy(slug=slug, kind=study.kind, raw_config=dict(study.config), config=study_config(study),
                               tables=export_tables(session, slug=slug, include_pilot=False))  # fmt: skip
    finally:
        db.dispose()


class ExportError(ValueError):
    """An export that cannot be read, the message naming the file and what is wrong."""


def read_export(path: Path) -> StoredStudy:
    """A study from its export: a zip (the dashboard's, ``/export``) or a folder of CSV files
    (``legibility export``), each with its ``study.json``. The tables are read as exported: a
    download with ``include_pilot`` keeps its pilots (the ``pilot`` column says who they are)."""
    files = _export_files(path)
    missing = [name for name in ("study.json", *(f"{t}.csv" for t in TABLES)) if name not in files]
    if missing:
        raise ExportError(f"{path}: no {missing[0]} (a study's export has study.json and a CSV per table)")
    try:
        header = json.loads(files["study.json"])
        tables = {name: from_csv(name, files[f"{name}.csv"]) for name in TABLES}
        return StoredStudy(slug=header["slug"], kind=header["kind"], raw_config=dict(header["config"]),
                           config=parse_study_config(header["config"]), tables=tables)
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: study.json is not an export's header ({exc})") from None
    except ValidationError as exc:
        raise ExportError(f"{path}: study.json's config is not valid: {exc.errors()[0]['msg']}") from None
    except ValueError as exc:
        raise ExportError(f"{path}: {exc}") from None


def _export_files(path: Path) -> dict[str, str]:
    """The export's files by name: a zip's members, or a folder's files."""
    if not path.exists():
        raise ExportError(f"{path}: no such file or folder")
    if path.is_dir():
        return {f.name: f.read_text() for f in path.iterdir() if f.suffix in (".csv", ".json")}
    if not zipfile.is_zipfile(path):
        raise ExportError(f"{path}: neither a zip nor a folder of a study's export")
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name).decode("utf-8") for name in archive.namelist()}


def load_study(url: str, slug: str) -> StudyData:
    """A study on a grid, its guesses joined with every model observer's reading."""
    return study_data(read_study(url, slug))


def study_data(stored: StoredStudy, *, guesses: bool = True) -> StudyData:
    """A stored study's tables as the analysis reads them. ``guesses``: people's guesses joined
    with every model observer's reading (a grid's so far); without them (a plane's learning
    study), its runs and episodes alone, what its outcomes and learning curves read."""
    config, tables = stored.config, stored.tables
    env = config.env()
    sigma = getattr(config, "parameters", LearningParameters()).sigma
    paths = _paths(tables["snippets"]) if guesses else {}
    return StudyData(
        slug=stored.slug,
        kind=stored.kind,
        env=env,
        sigma=sigma,
        guesses=_guesses(env, tables, paths, sigma=sigma) if guesses else pd.DataFrame(),
        trajectories=_trajectories(tables),
        episodes=tables["episodes"],
        paths=paths,
    )


def _paths(snippets: pd.DataFrame) -> dict[str, list[list[int]]]:
    out: dict[str, list[list[int]]] = {}
    for s in snippets[snippets["kind"] == "judgement"].itertuples(index=False):
        # databases from before migration 0002 lack the trajectory: use the longest prefix shown
        path = json.loads(s.trajectory) if isinstance(s.trajectory, str) else json.loads(s.cells)
        if len(path) > len(out.get(s.label, [])):
            out[s.label] = path
    return out


def _guesses(
    env: Environment, tables: dict[str, pd.DataFrame], paths: dict[str, list[list[int]]], *, sigma: float
) -> pd.DataFrame:
    responses = tables["responses"]
    snippets = tables["snippets"].set_index("snippet")
    cells_of = {sid: json.loads(c) for sid, c in snippets["cells"].items()}
    stop = responses["stop_step"].where(responses["mode"] == "stop")
    shown_length = [
        len(cells_of[sid]) - 1 if pd.isna(k) else int(k)
        for sid, k in zip(responses["snippet"], stop, strict=True)
    ]
    participants = tables["participants"].set_index("participant")
    everything = tuple(range(env.n_goals))
    seen_by = participants["shown_goals"].map(lambda text: tuple(json.loads(text))) if "shown_goals" in participants else {}
    seen = [seen_by.get(p, everything) for p in responses["participant"]]
    keys = list(zip(responses["snippet"], shown_length, seen, strict=True))
    utilities = _prefix_utilities(env, cells_of=cells_of, keys=keys, sigma=sigma)
    labels = responses["snippet"].map(snippets["label"])
    target = responses["target_goal"].to_numpy(dtype=int)
    status = participants["status"]
    frame = pd.DataFrame(
        {
            "participant": responses["participant"],
            "snippet": responses["snippet"].astype(int),
            "label": labels,
            "run": responses["run"],
            "condition": responses["condition"],
            "kind": responses["kind"],
            "mode": responses["mode"],
            "prefix_length": shown_length,
            "trajectory_length": [
                len(paths.get(label, cells_of[sid])) - 1
                for label, sid in zip(labels, responses["snippet"], strict=True)
            ],
            "chosen_goal": responses["goal"].astype(int),
            "target_goal": target,
            "correct": responses["correct"].astype(bool),
            "confidence": responses["confidence"],
            "response_time_ms": responses["response_time_ms"],
            "practice": responses["kind"] == "practice",
            "attention": responses["kind"] == "attention",
            "counted": responses["counted"].astype(bool),
            "stop_step": responses["stop_step"],
            "n_goals": env.n_goals,
            "excluded": responses["participant"].map(status).eq("excluded").to_numpy(),
            "prefix": [json.dumps(cells_of[sid][: k + 1]) for sid, k, _ in keys],
            "shown_goals": [json.dumps(list(goals)) for goals in seen],
        }
    )
    for model in MODELS:
        frame[f"features_{model}"] = [utilities[model][k] for k in keys]
    _add_model_readings(frame, target=target)
    return frame[[*GUESS_COLUMNS, *(f"features_{m}" for m in MODELS)]]


#: A guess's prefix: its snippet, the length shown, and the goals its participant was shown.
Key = tuple[Any, int, tuple[int, ...]]


def _prefix_utilities(
    env: Environment, *, cells_of: dict[Any, list[list[int]]], keys: list[Key], sigma: float
) -> dict[str, dict[Key, np.ndarray]]:
    """Each model's goal utilities of each (snippet, length shown, goals shown) prefix, for an
    observer who knows the goals shown (``known_environment``): -inf for a goal not shown.
    What a model says depends only on these: computed once per key."""
    utilities: dict[str, dict[Key, np.ndarray]] = {m: {} for m in MODELS}
    for key in set(keys):
        snippet, length, goals = key
        shown = [(row, col) for row, col in cells_of[snippet][: length + 1]]
        seen = known_environment(env, goals)
        for model in MODELS:
            known = goal_utilities(seen, shown, model, sigma=sigma)
            full = np.full(env.n_goals, -np.inf)
            full[sorted(set(goals))] = known  # known_environment keeps the goals in index order
            utilities[model][key] = known if seen is env else full
    return utilities


def _add_model_readings(frame: pd.DataFrame, *, target: np.ndarray) -> None:
    """P(g*) of the two probabilistic observers and Q-OBS-L's legibility, per guess."""
    rows = np.arange(len(frame))
    if len(frame):
        frame["p_target_Q-OBS-P"] = softmax(np.stack(frame["features_Q-OBS-P"].to_numpy()))[rows, target]
        frame["p_target_Q-OBS-D"] = softmax(np.stack(frame["features_Q-OBS-D"].to_numpy()))[rows, target]
        frame["legibility_Q-OBS-L"] = np.stack(frame["features_Q-OBS-L"].to_numpy())[rows, target]
    else:
        for column in ("p_target_Q-OBS-P", "p_target_Q-OBS-D", "legibility_Q-OBS-L"):
            frame[column] = pd.Series(dtype=float)


def _trajectories(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    runs = tables["runs"]
    feedback = tables["feedback"]
    human = feedback[feedback["source"] == "participant"].groupby("run").size()
    model = feedback[feedback["source"] != "participant"].groupby("run").size()
    forms = tables["conditions"].set_index("condition")["shaping"] if "shaping" in tables["conditions"] else {}
    out = pd.DataFrame(
        {
            "condition": runs["condition"],
            "observer": runs["observer"],
            "shaping": runs["condition"].map(forms) if len(forms) else None,  # the form each condition learnt with
            "run": runs["run"],
            "legibility": runs["final_legibility"].astype(float),
            "reached": runs["final_reached"].fillna(False).astype(bool),
            "trajectory": runs["final_trajectory"].map(
                lambda t: json.loads(t) if isinstance(t, str) else None
            ),
            "steps_trained": runs["steps_trained"],
            "human_feedback": runs["run"].map(human).fillna(0).astype(int),
            "model_feedback": runs["run"].map(model).fillna(0).astype(int),
            "withdrawn_updates": runs["withdrawn_updates"],
        }
    )
    total = out["human_feedback"] + out["model_feedback"]
    out["human_share"] = np.where(total > 0, out["human_feedback"] / total.where(total > 0, 1), np.nan)
    return out[list(TRAJECTORY_COLUMNS)]
