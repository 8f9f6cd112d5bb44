"""What a study will do that its config may not mean: the ``warnings`` of ``POST /studies`` (and of
``PUT /studies/{slug}/config``, and the builder's validation). A warning refuses nothing; the
numbers are those the participant loop (``server.participants.tasks``) will give."""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from legibility.observers import ObserverName
from server.enums import SnippetKind, SnippetMode, Strategy
from server.models import Snippet, Study
from server.studies.configs_schema import HumanFeedbackPolicy, JudgementStudyConfig, LearningStudyConfig


def design_warnings(
    session: Session | None, *, study: Study | None, config: LearningStudyConfig | JudgementStudyConfig
) -> list[str]:
    """The warnings of a study (``session`` and ``study``: read its stored judgement snippets;
    without them, a judgement study's shape comes from its config's own trajectories)."""
    warnings: list[str] = []
    tasks = config.tasks_per_participant
    shape = None
    if isinstance(config, JudgementStudyConfig):
        if session is not None and study is not None:
            shape = judgement_shape(session, study_id=study.id)
        elif config.from_study is None:  # a from_study's trajectories are known once it is read
            counts = [_prefixes_shown(config, item.path) for item in config.trajectories]
            shape = len(counts), max(counts, default=0)
    if shape is not None and shape[0] < tasks:
        trajectories, lengths = shape
        warnings.append(
            f"tasks_per_participant: each participant will get {trajectories} tasks, not {tasks}: "
            f"{trajectories} trajectories x 1 length each (a participant sees each trajectory once"
            + (f", at one of its {lengths} lengths)" if lengths > 1 else ")")
        )
        tasks = trajectories
    if isinstance(config, LearningStudyConfig):
        warnings += quota_warnings(config)
    warnings += attention_warnings(config, tasks=tasks)
    return warnings + placeholder_warnings(config)


#: The template's places still to fill in (``[your name]``): a warning, not an error.
_PLACEHOLDER = re.compile(r"\[[^\]\n]{1,80}\]")
_TEXTS = ("title", "consent_text", "instructions_text")


def placeholder_warnings(config: LearningStudyConfig | JudgementStudyConfig) -> list[str]:
    """A text that still holds the builder template's places to fill in (``[your name]``), each
    named once: participants would read them as they are."""
    out = []
    for name in _TEXTS:
        found = list(dict.fromkeys(_PLACEHOLDER.findall(getattr(config, name))))
        if found:
            verb = "is" if len(found) == 1 else "are"
            out.append(f"{name}: the template's {', '.join(found)} {verb} still to be filled in")
    return out


def snippets_per_episode(config: LearningStudyConfig, policy: HumanFeedbackPolicy) -> tuple[int, int]:
    """The snippets people judge in one judged episode of an every-step run: (if the episode takes
    the shortest path, if it runs long). People see steps K = 1, 1 + every_steps, ... of the
    episode short enough to show (K + 1 cells, at most ``max_snippet_cells``), up to its last step
    that does not end on the target (``server.runs.service``): a shortest path of d moves has d - 1
    of them, a long episode (a learner's early ones wander, up to ``max_steps``) all that fit."""
    env = config.env()
    shortest = int(env.moves_from_start()[env.target_index])
    longest = min(policy.max_snippet_cells - 1, config.parameters.max_steps)
    short = min(longest, shortest - 1)
    return policy.judged_steps(short), policy.judged_steps(longest)


def quota_warnings(config: LearningStudyConfig) -> list[str]:
    """The guesses the human conditions need against what the quota gives (participant_quota x
    tasks_per_participant), counted with the study's own workspace: a plane's lattice has longer
    episodes than a small grid, so more snippets an episode. Identical prefixes reused
    (``reuse_identical_prefixes``) need fewer."""
    short_need = long_need = 0  # if every episode is shortest, if episodes run long
    parts = []
    for condition in config.conditions:
        if condition.observer != ObserverName.HUMAN:
            continue
        policy = config.condition_policy(condition)
        if policy.strategy == Strategy.LEARNED:
            short_need += (policy.guess_budget or 0) * condition.runs
            long_need += (policy.guess_budget or 0) * condition.runs
            parts.append(f"{counted(condition.runs, 'run')} x a guess budget of {policy.guess_budget}")
            continue
        episodes = config.episodes if policy.judged_episodes == "all" else len(policy.judged_episodes)
        per_episode = snippets_per_episode(config, policy)
        short_need += condition.runs * episodes * per_episode[0] * policy.guesses_per_snippet
        long_need += condition.runs * episodes * per_episode[1] * policy.guesses_per_snippet
        parts.append(
            f"{counted(condition.runs, 'run')} x {counted(episodes, 'judged episode')} x up to "
            f"{counted(per_episode[1], 'snippet')} ({per_episode[0]} if it takes the shortest path) x "
            f"{counted(policy.guesses_per_snippet, 'guess', plural='guesses')}"
        )
    capacity = config.participant_quota * config.tasks_per_participant
    if long_need <= capacity:
        return []
    enough = -(-long_need // config.tasks_per_participant)
    return [
        f"participant_quota: the human conditions may need {long_need:,} guesses ({'; '.join(parts)}; "
        f"{short_need:,} if every episode takes the shortest path, fewer when identical prefixes are reused), "
        f"more than the quota gives: {config.participant_quota} participants x {config.tasks_per_participant} "
        f"tasks = {capacity:,}; a run waits when the quota is full: raise participant_quota to {enough} "
        "or tasks_per_participant"
    ]


def _prefixes_shown(config: JudgementStudyConfig, path: list[list[Any]]) -> int:
    """How many prefixes of a trajectory the study stores (as ``service`` makes its snippets)."""
    if config.mode == SnippetMode.STOP:
        return 1
    workspace = config.workspace()
    return len(workspace.prefixes(workspace.read_path(path), config.prefix_fractions))


def judgement_shape(session: Session, *, study_id: int) -> tuple[int, int]:
    """A judgement study's trajectories, and the most lengths (prefixes) one of them has."""
    per_position = (
        select(Snippet.position, func.count().label("lengths"))
        .where(Snippet.study_id == study_id, Snippet.kind == SnippetKind.JUDGEMENT)
        .group_by(Snippet.position)
        .subquery()
    )
    row = session.execute(select(func.count(), func.max(per_position.c.lengths)).select_from(per_position)).one()
    return int(row[0] or 0), int(row[1] or 0)


def counted(n: int, word: str, *, plural: str | None = None) -> str:
    """``n`` and the word, plural unless one: "1 run", "3 runs", "2 guesses" (``plural``)."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def attention_warnings(config: LearningStudyConfig | JudgementStudyConfig, *, tasks: int) -> list[str]:
    """Checks that will never be shown (one comes after every ``every`` tasks, none after the last),
    and a screen-out that nothing can trigger."""
    checks = config.attention_checks
    if checks is None:
        if config.screen_out_url or config.screen_out_code:
            field = "screen_out_url" if config.screen_out_url else "screen_out_code"
            return [f"{field}: the study has no attention_checks, so nobody is screened out"]
        return []
    out = []
    shown = min(len(checks.items), max(tasks - 1, 0) // checks.every)
    if shown < len(checks.items):
        seen = "no attention check" if shown == 0 else f"{shown} of the {len(checks.items)} attention checks"
        out.append(
            f"attention_checks: each participant will see {seen}: one comes after every {checks.every} tasks, "
            f"none after the last of their {tasks} tasks"
        )
    if 0 < shown < checks.max_failures:
        out.append(
            f"attention_checks.max_failures: {checks.max_failures}, but each participant sees only {shown} "
            f"attention check{'s' if shown > 1 else ''} (each check is shown once), so nobody is excluded or "
            "screened out: lower max_failures or add checks"
        )
    return out
