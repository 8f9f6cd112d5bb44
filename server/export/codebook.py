"""The data dictionary of an export: every table's columns, in order, with type,
unit and meaning. ``server.export.service`` builds its tables from these definitions and
ships them as ``codebook.csv``, so the two cannot disagree.

Conventions used throughout: a cell is ``[row, col]``, row 0 at the top, col 0 at
the left; a goal index is 0-based into the study environment's ``goals`` (in
``study.json``; the target is ``target``, index 0 for the presets); times are ISO
8601 in UTC; JSON columns hold JSON text.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from server.limits import CONFIDENCE_MAX, CONFIDENCE_MIN


@dataclass(frozen=True)
class Column:
    name: str
    type: str
    """integer, number, boolean, string, date (ISO 8601, UTC), datetime (ISO 8601, UTC) or json (JSON text)."""
    description: str
    unit: str = ""


#: A goal index, as the codebook says it everywhere.
_GOAL = "0-based index into the environment's goals (study.json), not the position on the screen"
_CELLS = ("JSON list from the start of cells [row, col] (row 0 at the top, col 0 at the left) on a grid, "
          "or of points [x, y] (x to the right, y up; timed: [x, y, t], t in seconds) on a plane (a learning "
          "study's learners move on the plane's lattice: their paths are its cells' centres, and study.json's "
          "lattice gives its resolution, rows and cols)")

CODEBOOK: dict[str, tuple[Column, ...]] = {
    "conditions": (
        Column("condition", "string", "Condition name (unique in the study; defaults to its observer)"),
        Column("observer", "string", "Who gives O-hat: human, Q-L, Q-OBS-D, Q-OBS-P or Q-OBS-L"),
        Column("runs", "integer", "Learning runs in the condition", "runs"),
        Column("shaping", "string", "How feedback enters the condition's learning: paper, cost, potential or "
               "policy (docs/method.md); empty for a judgement study"),
        Column("consistency", "number", "Policy shaping's C, the probability that a label is right "
               "(empty for the other forms)", "0-1"),
        Column("estimated_consistency", "number", "Human conditions: share of the counted guesses naming the "
               "goal the method's inference finds most likely at the prefix's cell (C estimated from people; "
               "empty without such a guess)", "0-1"),
        Column("consistency_guesses", "integer", "Human conditions: the guesses estimated_consistency counts "
               "(those at cells where one goal is the most likely)", "guesses"),
    ),
    "runs": (
        Column("run", "integer", "Run id (key; referenced by episodes, snippets, responses, feedback)"),
        Column("condition", "string", "The run's condition"),
        Column("observer", "string", "The condition's observer"),
        Column("index", "integer", "Run number in the study: its random stream is (seed, index)"),
        Column("seed", "integer", "Root seed of the study's random numbers"),
        Column("status", "string", "waiting (for a snippet's guesses), running or done"),
        Column("episode", "integer", "Current episode, 0-based", "episodes"),
        Column("step", "integer", "Current step within the episode, 0-based", "steps"),
        Column("steps_trained", "integer", "Q-updates applied so far", "steps"),
        Column("final_legibility", "number", "Legibility lambda of the final greedy rollout; empty if it "
               "does not reach the target or the run is not done", "0-1"),
        Column("final_reached", "boolean", "The final greedy rollout reaches the target (empty until done)"),
        Column("final_trajectory", "json", f"The final greedy rollout: {_CELLS}"),
        Column("withdrawn_updates", "integer", "Updates that used guesses of participants who later withdrew (a learned run: the "
               "guesses of withdrawn participants in the model version it was trained on)"),
        Column("model_version", "integer", "Learned strategy: the model version (model_versions.version) the "
               "run was last trained on, from its initial Q-table; empty for other runs"),
    ),
    "episodes": (
        Column("run", "integer", "Run id"),
        Column("condition", "string", "The run's condition"),
        Column("episode", "integer", "Episode number, 0-based", "episodes"),
        Column("length", "integer", "Steps taken in the episode", "steps"),
        Column("terminated", "boolean", "The episode ended on the target (false: truncated at max_steps)"),
        Column("trajectory", "json", f"The training episode: {_CELLS}"),
        Column("greedy_reached", "boolean", "The greedy rollout after this episode reaches the target"),
        Column("greedy_legibility", "number", "Lambda of that greedy rollout; empty if it does not reach "
               "the target (averages over this column are over reaching runs only)", "0-1"),
        Column("greedy_trajectory", "json", f"The greedy rollout after this episode: {_CELLS}"),
    ),
    "snippets": (
        Column("snippet", "integer", "Snippet id (key; referenced by responses and feedback)"),
        Column("kind", "string", "learning (a prefix of a run's episode), judgement (a prefix of a fixed "
               "trajectory), practice or attention (known-answer items: not data about the agent)"),
        Column("mode", "string", "prefix (the prefix is shown) or stop (played until the participant stops it)"),
        Column("label", "string", "Judgement: the trajectory's label; practice/attention: the item's label"),
        Column("position", "integer", "Order of a practice or attention item; judgement: the trajectory index"),
        Column("run", "integer", "Run id of a learning snippet (empty otherwise)"),
        Column("condition", "string", "Condition of a learning snippet (empty otherwise)"),
        Column("episode", "integer", "Episode of a learning snippet, 0-based", "episodes"),
        Column("prefix_steps", "integer", "K: steps shown (cells - 1)", "steps"),
        Column("cells", "json", f"The cells shown: {_CELLS}"),
        Column("trajectory", "json", f"Judgement: the whole trajectory this is a prefix of: {_CELLS}"),
        Column("fraction", "number", "Judgement: the fraction of the trajectory's duration shown (prefix mode: "
               "this prefix's, a grid's rounded to whole steps; stop mode: the part played, all but the "
               "arrival on a goal); empty for other kinds", "0-1"),
        Column("target_goal", "integer", f"The right answer: {_GOAL}"),
        Column("guesses", "integer", "Counted guesses (learning, judgement); practice and attention rows: "
               "every answer given", "answers"),
        Column("target_guesses", "integer", "Of those, the ones naming the target", "answers"),
        Column("status", "string", "open, resolved (enough guesses), fallback (deadline passed: a model "
               "answered); practice and attention rows: known_answer (they never resolve)"),
        Column("o_hat", "number", "O-hat given to the learner: share of guesses naming the target; empty "
               "until resolved, for a fallback (the model's value is the feedback row's, source "
               "model:<observer>) and for other kinds", "0-1"),
        Column("reused_from", "integer", "Always empty (kept so the columns stay the same): a reused prefix "
               "is the same snippet, and its feedback rows name every run that applied it"),
        Column("created_at", "datetime", "When the snippet was published"),
        Column("resolved_at", "datetime", "When it was resolved or fell back"),
        Column("query_score", "number", "Learned strategy: the query's score when chosen (the model's "
               "uncertainty at the prefix's cell times the runs passing through it); empty otherwise"),
        Column("chosen_by_version", "integer", "Learned strategy: the model version whose uncertainty chose "
               "this query (its run is empty: a query belongs to the condition)"),
    ),
    "participants": (
        Column("participant", "string", "Random public id (platform ids only in payments)"),
        Column("status", "string", "active, completed or excluded (failed max_failures attention checks; its "
               "later answers are not counted); a withdrawn participant is in no table (their answers are "
               "deleted; the dashboard counts withdrawals)"),
        Column("pilot", "boolean", "A pilot participant (left out of exports unless asked for)"),
        Column("consented_at", "datetime", "Consent time"),
        Column("completed_at", "datetime", "Completion time"),
        Column("practice_done", "integer", "Practice items answered", "items"),
        Column("tasks_done", "integer", "Learning or judgement tasks answered", "tasks"),
        Column("attention_done", "integer", "Attention checks answered", "items"),
        Column("attention_failed", "integer", "Attention checks answered wrongly", "items"),
        Column("questionnaire_done", "boolean", "The questionnaire was submitted"),
        Column("shown_goals", "json", "The goals this participant was shown (indices into the environment's "
               "goals, from 0): every goal, or their set of a judgement study's shown_goals"),
    ),
    "responses": (
        Column("response_id", "string", "Client-made id of the answer, unique per participant (resending it is harmless)"),
        Column("participant", "string", "Public id of the participant"),
        Column("pilot", "boolean", "The participant is a pilot"),
        Column("snippet", "integer", "Snippet id answered"),
        Column("kind", "string", "The snippet's kind: learning, judgement, practice or attention"),
        Column("mode", "string", "prefix or stop"),
        Column("run", "integer", "Run id of a learning snippet"),
        Column("condition", "string", "Condition of a learning snippet"),
        Column("episode", "integer", "Episode of a learning snippet, 0-based", "episodes"),
        Column("prefix_steps", "integer", "K of the snippet (stop mode: of the whole trajectory played)", "steps"),
        Column("goal", "integer", f"The goal chosen: {_GOAL}"),
        Column("shown_index", "integer", "Position of the chosen goal on this participant's screen (goal "
               "order and colours are shuffled per participant), 0-based"),
        Column("target_goal", "integer", f"The right answer: {_GOAL}"),
        Column("correct", "boolean", "goal == target_goal"),
        Column("counted", "boolean", "The guess counted towards its snippet (a learning or judgement snippet "
               "still open, the participant active or completed); false for practice and attention"),
        Column("confidence", "integer", "Confidence if asked", f"{CONFIDENCE_MIN}-{CONFIDENCE_MAX} Likert"),
        Column("response_time_ms", "number", "Time from the snippet shown to the answer (client clock)", "ms"),
        Column("stop_step", "integer", "Stop mode: the step at which the participant stopped the playback", "steps"),
        Column("stop_time_ms", "number", "Stop mode: time to the stop", "ms"),
        Column("fraction_shown", "number", "Judgement: the fraction of the trajectory's duration seen (prefix "
               "mode: the snippet's fraction; stop mode: where the participant stopped it)", "0-1"),
        Column("client_shown_at", "string", "Client timestamp when shown, as sent"),
        Column("client_answered_at", "string", "Client timestamp when answered, as sent"),
        Column("focus_lost", "boolean", "The page lost focus during the task"),
        Column("created_at", "datetime", "Server time the answer was stored"),
    ),
    "judgements": (
        Column("participant", "string", "Public id of the participant"),
        Column("pilot", "boolean", "The participant is a pilot"),
        Column("trajectory", "integer", "The trajectory judged: its index in the study's trajectories (snippets' position)"),
        Column("label", "string", "The trajectory's label"),
        Column("mode", "string", "prefix (a prefix was shown) or stop (played until the participant stopped it)"),
        Column("fraction_shown", "number", "The fraction of the trajectory's duration seen (prefix mode: the "
               "prefix's; stop mode: where the participant stopped it)", "0-1"),
        Column("guess", "integer", f"The goal chosen: {_GOAL}"),
        Column("target", "integer", f"The goal the trajectory heads for: {_GOAL}"),
        Column("correct", "boolean", "guess == target"),
        Column("confidence", "integer", "Confidence if asked", f"{CONFIDENCE_MIN}-{CONFIDENCE_MAX} Likert"),
        Column("response_time_ms", "number", "Time from the snippet shown (its motion ended or stopped) to the "
               "answer (client clock)", "ms"),
        Column("stop_time_ms", "number", "Stop mode: time from the motion's start to the stop", "ms"),
        Column("model_target_probability", "number", "The model's P(target | the trajectory up to fraction_shown): "
               "the method's goal inference (a plane's with its rationality) over the goals this participant was "
               "shown (renormalised over them, as the analysis fits them), as "
               "legibility.workspace.target_probability_at computes it", "0-1"),
        Column("counted", "boolean", "The guess counted (the participant active or completed when answering)"),
    ),
    "feedback": (
        Column("run", "integer", "Run id"),
        Column("condition", "string", "The run's condition"),
        Column("seq", "integer", "0-based index of the update in the run (replay order)"),
        Column("episode", "integer", "Episode, 0-based", "episodes"),
        Column("step", "integer", "K of the judged prefix (1-based step within the episode)", "steps"),
        Column("o_hat", "number", "O-hat applied at this update (reward r + beta O-hat)", "0-1"),
        Column("source", "string", "participant (people's guesses) or model:<observer> (a fallback model)"),
        Column("snippet", "integer", "Snippet whose guesses gave O-hat (empty for model feedback)"),
        Column("guesses", "integer", "Guesses behind this O-hat", "answers"),
        Column("withdrawn_guesses", "integer", "Of those, guesses of participants who later withdrew", "answers"),
    ),
    "model_versions": (
        Column("condition", "string", "The learned condition"),
        Column("version", "integer", "0: the fallback observer (no guesses yet); then one per refit"),
        Column("family", "string", "boltzmann (the method's goal inference with rationality and lapse), logit (a "
               "multinomial logit on the prefix's cell) or fallback:<observer>"),
        Column("parameters", "json", "The fitted parameters by name"),
        Column("intervals", "json", "95 % intervals by name (boltzmann rationality and lapse: profile likelihood; logit: "
               "Wald); null at an end that runs into the search bound (unbounded)"),
        Column("held_out", "json", "Per family: mean 5-fold held-out log-likelihood per guess (the selection)"),
        Column("log_likelihood", "number", "Log-likelihood of the guesses it was fitted to"),
        Column("n_guesses", "integer", "Guesses it was fitted to (every counted guess so far)", "answers"),
        Column("withdrawn_guesses", "integer", "Of those, guesses of participants who later withdrew", "answers"),
        Column("success_rate", "number", "Share of the condition's runs, trained on it, that reach the target",
               "0-1"),
        Column("mean_legibility", "number", "Mean lambda (the method's goal inference) of those that reach it", "0-1"),
        Column("mean_model_legibility", "number", "Mean lambda of those runs as read by this model", "0-1"),
        Column("guesses", "json", "The guesses it was fitted to, in order: [[cell index, goal index], ...] "
               "(cell index = row * cols + col; goal index as elsewhere)"),
        Column("target_table", "json", "O-hat per cell index that the runs were trained on (null: walls)"),
        Column("created_at", "datetime", "When the version was stored"),
    ),
    "questionnaire": (
        Column("participant", "string", "Public id of the participant"),
        Column("question_id", "string", "The question's id in the study config"),
        Column("answer", "string", "The answer as given (Likert: 1-7 as text)"),
    ),
    "refusals": (
        Column("day", "date", "A day (UTC) on which visitors declined consent"),
        Column("refusals", "integer", "How many declined that day (nothing else is kept of them)"),
    ),
}  # fmt: skip

#: The payments table (only with ``--payments``: it holds platform ids).
PAYMENTS: tuple[Column, ...] = (
    Column("participant", "string", "Public id of the participant"),
    Column("external_id", "string", "Platform participant id (PROLIFIC_PID)"),
    Column("external_study", "string", "Platform study id (STUDY_ID)"),
    Column("external_session", "string", "Platform session id (SESSION_ID)"),
    Column("status", "string", "The participant's status"),
    Column(
        "outcome", "string",
        "completed (the completion code) or screened_out (excluded by the attention checks: the screen-out "
        "code); empty while active or once withdrawn",
    ),
    Column("pilot", "boolean", "A pilot participant (a preview link, a bot, a pilot study)"),
    Column("receipt", "string", "Completion receipt shown to the participant"),
    Column("completed_at", "datetime", "Completion time"),
)

#: Columns of codebook.csv.
CODEBOOK_COLUMNS = ("table", "column", "type", "unit", "description")


def codebook_table(*, payments: bool = False) -> pd.DataFrame:
    """The data dictionary as a table: one row per column of every exported table."""
    tables = dict(CODEBOOK) | ({"payments": PAYMENTS} if payments else {})
    rows = [(t, c.name, c.type, c.unit, c.description) for t, columns in tables.items() for c in columns]
    return pd.DataFrame(rows, columns=list(CODEBOOK_COLUMNS))
