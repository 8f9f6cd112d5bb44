"""Prometheus metrics (``GET /metrics``, behind the admin token; docs/monitoring.md lists them).

Two kinds:

- counted as things happen, in the process they happen in: requests (a histogram by route
  template), answers stored, database errors. With several uvicorn workers each process
  writes its values to files in ``PROMETHEUS_MULTIPROC_DIR`` (set by ``legibility serve``, a
  fresh directory per start) and a scrape, answered by any one worker, sums them all
  (prometheus-client's multiprocess mode);
- read from the database at scrape time, with one statement of cheap COUNTs: participants
  active, snippets open and awaited, the trainer's queue and lag. The database is shared by
  every worker, so whichever answers the scrape reads the same values.

The per-request cost is one histogram observation (a label lookup in a plain dict, no lock
but prometheus-client's own around the value).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from datetime import datetime
from typing import Any

from prometheus_client import REGISTRY, CollectorRegistry, Counter, Histogram, generate_latest, multiprocess
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from sqlalchemy.sql.elements import ColumnElement

from server.db import Database
from server.enums import JUDGED_KINDS, ParticipantStatus, RunStatus, SnippetStatus, StudyState
from server.models import Participant, Run, Snippet, Study, utcnow
from server.storage import TroubleKind

#: Where prometheus-client's multiprocess mode keeps each process's values (read at import).
MULTIPROCESS_DIR = "PROMETHEUS_MULTIPROC_DIR"
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

ANSWERS = Counter(
    "legibility_answers", "Answers stored: counted once committed, a resent (duplicate) answer not again."
)
REQUEST_SECONDS = Histogram(
    "legibility_request_duration_seconds",
    "Time from a request's arrival to the end of its answer, by route template.",
    ["route", "method", "status"],
    # the participant loop answers in ~1 ms; a lock wait or a big export takes seconds
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0),
)
DATABASE_ERRORS = Counter(
    "legibility_database_errors",
    "Database failures: busy (a lock not granted in time: 503 busy), storage (a full disk, an I/O "
    "error, an unreachable server: 503 storage_unavailable), other (a bug: 500); by who met them.",
    ["kind", "source"],
)
ERROR_KINDS: tuple[TroubleKind | str, ...] = ("busy", "storage", "other")
for _kind in ERROR_KINDS:  # every series from the start (rate() needs the zero), and each
    for _source in ("request", "worker"):  # process's value file made now, not on a full disk
        DATABASE_ERRORS.labels(_kind, _source)

#: The label of a request no route matched (a 404), so stray paths never make new series.
UNMATCHED = "unmatched"
_STATUS_CLASSES = {1: "1xx", 2: "2xx", 3: "3xx", 4: "4xx", 5: "5xx"}
_children: dict[tuple[str, str, int], Any] = {}


#: Methods named in the label; a client's invented one is "other" (no new series per method).
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


def observe_request(route: str, *, method: str, status: int, seconds: float) -> None:
    """One request's time. The labelled child is kept here (a plain dict read: ``labels()``
    takes a lock and builds a key every time)."""
    key = (route, method if method in _METHODS else "other", status)
    child = _children.get(key)
    if child is None:
        child = _children[key] = REQUEST_SECONDS.labels(key[0], key[1], _STATUS_CLASSES.get(status // 100, "other"))
    child.observe(seconds)


def answer_stored(ack: dict[str, Any]) -> None:
    """``Database.run``'s ``committed`` hook of an answer: counts it unless it was a resend."""
    if not ack.get("duplicate", True):
        ANSWERS.inc()


def database_error(kind: str, *, source: str) -> None:
    DATABASE_ERRORS.labels(kind, source).inc()


class StudyCollector(Collector):
    """The gauges read from the database when scraped."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def collect(self) -> Iterable[Metric]:
        now = utcnow()
        with self.db.read() as session:
            row = session.execute(select(*_gauge_columns(now))).one()
        (active, open_snippets, awaited, queued, oldest_update, overdue, oldest_deadline) = row
        yield _gauge("legibility_participants_active", "Participants joined and not yet done, withdrawn or excluded.", value=active)
        yield _gauge("legibility_snippets_open", "Snippets (learning and judgement) still collecting guesses.", value=open_snippets)
        yield _gauge("legibility_snippets_awaited", "Open snippets a learner is waiting for before it trains on.", value=awaited)
        yield _gauge("legibility_trainer_runs_queued",
                     "Simulated runs of active studies the background trainer still has to train.", value=queued)  # fmt: skip
        yield _gauge("legibility_trainer_lag_seconds",
                     "Seconds since the queued run stored longest ago last advanced (0: none queued).",
                     value=_seconds_since(oldest_update, now))  # fmt: skip
        yield _gauge("legibility_snippets_overdue",
                     "Open snippets of active studies past their deadline, not yet resolved by the worker.", value=overdue)  # fmt: skip
        yield _gauge("legibility_deadline_lag_seconds",
                     "Seconds the most overdue snippet is past its deadline (0: none).",
                     value=_seconds_since(oldest_deadline, now))  # fmt: skip


def _gauge_columns(now: datetime) -> list[ColumnElement[Any]]:
    active_study = select(Study.id).where(Study.status == StudyState.ACTIVE)
    queued = (Run.status == RunStatus.RUNNING, Run.study_id.in_(active_study))
    overdue = (
        Snippet.status == SnippetStatus.OPEN, Snippet.deadline_at.is_not(None), Snippet.deadline_at <= now,
        Snippet.study_id.in_(active_study),
    )  # fmt: skip
    count = func.count()
    return [
        select(count).select_from(Participant).where(Participant.status == ParticipantStatus.ACTIVE).scalar_subquery(),
        select(count).select_from(Snippet)
        .where(Snippet.status == SnippetStatus.OPEN, Snippet.kind.in_(JUDGED_KINDS)).scalar_subquery(),
        select(func.count(Run.waiting_snippet_id.distinct()))
        .where(Run.status == RunStatus.WAITING).scalar_subquery(),
        select(count).select_from(Run).where(*queued).scalar_subquery(),
        select(func.min(Run.updated_at)).where(*queued).scalar_subquery(),
        select(count).select_from(Snippet).where(*overdue).scalar_subquery(),
        select(func.min(Snippet.deadline_at)).where(*overdue).scalar_subquery(),
    ]  # fmt: skip


def _gauge(name: str, documentation: str, *, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, documentation, value=float(value))


def _seconds_since(moment: Any, now: datetime) -> float:
    if moment is None:
        return 0.0
    if isinstance(moment, str):  # SQLite's MIN() of a datetime column comes back as its text
        moment = datetime.fromisoformat(moment)
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=now.tzinfo)
    return max((now - moment).total_seconds(), 0.0)


def render(*, db: Database) -> bytes:
    """The text exposition of every metric: this process's (or, in multiprocess mode, every
    worker's, summed) and the database's."""
    if os.environ.get(MULTIPROCESS_DIR):
        counted = CollectorRegistry()
        multiprocess.MultiProcessCollector(counted)  # type: ignore[no-untyped-call]
    else:
        counted = REGISTRY  # also the process's own (CPU, memory, GC) collectors
    scraped = CollectorRegistry(auto_describe=False)
    scraped.register(StudyCollector(db))
    return generate_latest(counted) + generate_latest(scraped)
