"""Tidy data of a study, joined with what each model observer says of every snippet.

``load_study(url, slug)`` reads the database the server writes (SQLite file or
any SQLAlchemy URL) and returns a :class:`StudyData` of DataFrames with the
fixed columns below.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pandas as pd
from sqlalchemy import select

from legibility.environment import Environment
from legibility.inference import goal_probability_table
from server.db import Database
from server.export import export_tables
from server.models import Study
from server.studies import study_config

#: Model observers whose goal distributions are joined to every guess.
MODELS = ("Q-OBS-P", "Q-OBS-D", "Q-OBS-L")

#: One row per guess.
GUESS_COLUMNS = (
    "participant", "snippet", "label", "run", "condition", "kind", "mode", "prefix_length", "trajectory_length",
    "chosen_goal", "target_goal", "correct", "confidence", "response_time_ms", "practice", "attention", "counted",
    "stop_step", "n_goals", "p_target_Q-OBS-P", "p_target_Q-OBS-D", "legibility_Q-OBS-L",
)  # fmt: skip
#: One row per learned trajectory (the final greedy rollout of a run).
TRAJECTORY_COLUMNS = (
    "condition", "observer", "run", "legibility", "reached", "trajectory", "steps_trained",
    "human_feedback", "model_feedback", "human_share", "withdrawn_updates",
)  # fmt: skip


@dataclass
class StudyData:
    slug: str
    kind: str
    env: Environment
    guesses: pd.DataFrame
    """GUESS_COLUMNS, plus ``features_<model>``: per goal, the model's utility u_g."""
    trajectories: pd.DataFrame
    episodes: pd.DataFrame
    """The exported episodes table (greedy legibility after each episode)."""
    paths: dict[str, list[list[int]]]
    """Judgement studies: the whole trajectory behind each label."""


def goal_utilities(env: Environment, cells: list[list[int]], model: str) -> np.ndarray:
    """Per goal, the utility u_g whose softmax (inverse temperature 1) is the model's P(g | prefix).

    Q-OBS-P: d(s0, g) - d(q, g) + log P(g) (the DESIGN's goal inference);
    Q-OBS-D: -sigma d(q, g) with the DESIGN's sigma = 0.3 (rationality 1 is the observer itself);
    Q-OBS-L: the prefix legibility computed with g as the target.
    """
    d = env.goal_distances.astype(float)
    here = env.index(tuple(cells[-1]))
    if model == "Q-OBS-P":
        return d[env.start_index] - d[here] + np.log(env.prior_weights)
    if model == "Q-OBS-D":
        return -0.3 * d[here]
    if model == "Q-OBS-L":
        table = goal_probability_table(env)
        p = table[[env.index(tuple(c)) for c in cells]]  # [K+1, G]
        k = len(cells) - 1
        if k == 0:
            return np.ones(env.n_goals)
        weights = k - np.arange(k + 1, dtype=float)
        return (weights[:, None] * p).sum(axis=0) / weights.sum()
    raise ValueError(f"model: unknown {model!r}")


def softmax(u: np.ndarray, rationality: float = 1.0) -> np.ndarray:
    z = rationality * np.asarray(u, dtype=float)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def load_study(url: str, slug: str) -> StudyData:
    db = Database(url)
    try:
        with db.transaction() as session:
            study = session.scalars(select(Study).where(Study.slug == slug)).one()
            env = study_config(study).env()
            kind = study.kind
            tables = export_tables(session, slug=slug, include_pilot=False)
    finally:
        db.dispose()
    paths = _paths(tables["snippets"])
    return StudyData(
        slug=slug,
        kind=kind,
        env=env,
        guesses=_guesses(env, tables, paths),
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
    env: Environment, tables: dict[str, pd.DataFrame], paths: dict[str, list[list[int]]]
) -> pd.DataFrame:
    responses = tables["responses"]
    snippets = tables["snippets"].set_index("snippet")
    rows = []
    features: dict[str, list[np.ndarray]] = {m: [] for m in MODELS}
    for r in responses.itertuples(index=False):
        s = snippets.loc[r.snippet]
        cells = json.loads(s["cells"])
        shown = cells
        if r.mode == "stop" and not pd.isna(r.stop_step):
            shown = cells[: int(r.stop_step) + 1]
        for model in MODELS:
            features[model].append(goal_utilities(env, shown, model))
        target = int(r.target_goal)
        rows.append(
            {
                "participant": r.participant, "snippet": int(r.snippet), "label": s["label"],
                "run": None if pd.isna(r.run) else int(r.run), "condition": r.condition, "kind": r.kind,
                "mode": r.mode, "prefix_length": len(shown) - 1,
                "trajectory_length": len(paths.get(s["label"], cells)) - 1,
                "chosen_goal": int(r.goal), "target_goal": target, "correct": bool(r.correct),
                "confidence": r.confidence, "response_time_ms": r.response_time_ms,
                "practice": r.kind == "practice", "attention": r.kind == "attention", "counted": bool(r.counted),
                "stop_step": r.stop_step, "n_goals": env.n_goals,
                "p_target_Q-OBS-P": softmax(features["Q-OBS-P"][-1])[target],
                "p_target_Q-OBS-D": softmax(features["Q-OBS-D"][-1])[target],
                "legibility_Q-OBS-L": features["Q-OBS-L"][-1][target],
            }
        )  # fmt: skip
    frame = pd.DataFrame(rows, columns=list(GUESS_COLUMNS))
    for model in MODELS:
        frame[f"features_{model}"] = features[model] if rows else []
    return frame


def _trajectories(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    runs = tables["runs"]
    feedback = tables["feedback"]
    human = feedback[feedback["source"] == "participant"].groupby("run").size()
    model = feedback[feedback["source"] != "participant"].groupby("run").size()
    out = pd.DataFrame(
        {
            "condition": runs["condition"],
            "observer": runs["observer"],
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
