"""Learning outcomes: trajectories learned with human feedback against each
simulated observer and Q-L (Mann-Whitney U, rank-biserial, Holm).

The per-condition summary is the simulation's own (``legibility.experiment.summarize``):
a study's runs are sessions of its conditions, so both report the same numbers.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from legibility.environment import Environment
from legibility.experiment import summarize, trajectory_standing
from legibility.observers import ObserverName

#: Columns of :func:`learning_outcomes`.
OUTCOME_COLUMNS = (
    "condition", "observer", "shaping", "runs", "successes", "success_rate", "mean_legibility", "sem",
    "human_share", "fallback_share", "baseline", "u_statistic", "p_value", "p_holm", "rank_biserial",
    "mean_length", "shortest_share", "mean_frontier_gap",
)  # fmt: skip


def _as_sessions(trajectories: pd.DataFrame, *, env: Environment | None) -> pd.DataFrame:
    """The final trajectories as the core's sessions table (``legibility.experiment``), one
    session per run, so that one ``summarize`` tests every condition; with ``env``, each
    trajectory's standing against the frontier."""
    paths = trajectories["trajectory"]
    lengths = [len(p) - 1 if isinstance(p, list) else np.nan for p in paths]
    standing = (
        [
            trajectory_standing(env, length=int(n), reached=bool(r), legibility=float(v))
            if isinstance(p, list) else (np.nan, np.nan, np.nan)
            for p, n, r, v in zip(paths, lengths, trajectories["reached"], trajectories["legibility"], strict=True)
        ]
        if env is not None
        else [(np.nan, np.nan, np.nan)] * len(paths)
    )  # fmt: skip
    return pd.DataFrame(
        {
            "env": env.name if env is not None else "study",
            "algorithm": trajectories["condition"],
            "session": trajectories["run"],
            "seed": np.nan,
            "legibility": trajectories["legibility"].astype(float),
            "reached": trajectories["reached"].astype(bool),
            "trajectory": paths,
            "trajectory_length": lengths,
            "steps_trained": trajectories["steps_trained"],
            "final_episode_length": np.nan,
            "shortest_length": [s[0] for s in standing],
            "frontier_legibility": [s[1] for s in standing],
            "frontier_gap": [s[2] for s in standing],
        }
    )


def learning_outcomes(
    trajectories: pd.DataFrame, *, baseline: str | None = None, env: Environment | None = None
) -> pd.DataFrame:
    """Per condition: success rate, legibility of successful runs, feedback share from
    people, and the Mann-Whitney test against ``baseline`` (default: the Q-L
    condition if there is one, else the first condition). With the study's ``env``
    the summary also says where the trajectories stand against the frontier."""
    if trajectories.empty:
        return pd.DataFrame(columns=list(OUTCOME_COLUMNS))
    conditions = list(dict.fromkeys(trajectories["condition"]))
    if baseline is None:
        q_l = trajectories.loc[trajectories["observer"] == ObserverName.Q_L, "condition"]
        baseline = str(q_l.iloc[0]) if len(q_l) else conditions[0]
    sessions = _as_sessions(trajectories, env=env)
    summary = summarize(sessions, baseline=baseline).set_index("algorithm")
    by_condition = trajectories.groupby("condition", sort=False)
    observer = by_condition["observer"].first()
    human_share = by_condition["human_share"].mean()
    out = pd.DataFrame(
        {
            "condition": conditions,
            "observer": observer.reindex(conditions).to_numpy(),
            "shaping": by_condition["shaping"].first().reindex(conditions).to_numpy()
            if "shaping" in trajectories else None,
            "runs": summary.loc[conditions, "sessions"].to_numpy(),
            "successes": summary.loc[conditions, "successes"].to_numpy(),
            "success_rate": summary.loc[conditions, "success_rate"].to_numpy(),
            "mean_legibility": summary.loc[conditions, "mean_legibility"].to_numpy(),
            "sem": summary.loc[conditions, "sem"].to_numpy(),
            "human_share": human_share.reindex(conditions).to_numpy(),
            "baseline": baseline,
            "u_statistic": summary.loc[conditions, "u_statistic"].to_numpy(),
            "p_value": summary.loc[conditions, "p_value_vs_q_l"].to_numpy(),
            "p_holm": summary.loc[conditions, "p_holm_vs_q_l"].to_numpy(),
            "rank_biserial": summary.loc[conditions, "rank_biserial"].to_numpy(),
            **{name: summary.loc[conditions, name].to_numpy()
               for name in ("mean_length", "shortest_share", "mean_frontier_gap")},
        }
    )  # fmt: skip
    # of a human condition's updates, the share a model gave instead of people
    out["fallback_share"] = np.where(out["observer"] == ObserverName.HUMAN, 1 - out["human_share"], np.nan)
    return out[list(OUTCOME_COLUMNS)]
