"""Participant routes (the method, docs/method.md). Thin: each is one transaction around a service."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import orjson
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from server.api import errors
from server.dependencies import AUTHORIZATION_HEADER, DatabaseDep, TokenDep, bearer, database
from server.metrics import answer_stored
from server.models import Participant, utcnow
from server.participants.answers import submit_response
from server.participants.identity import authenticate, join
from server.participants.questionnaire import answer_questionnaire
from server.participants.rates import JoinRates
from server.participants.schemas import (
    Ack,
    JoinAnswer,
    JoinRequest,
    NextTask,
    PublicStudy,
    QuestionnaireRequest,
    ResponseRequest,
    Stored,
    Withdrawn,
)
from server.participants.tasks import next_task
from server.participants.withdrawal import withdraw
from server.settings import Settings
from server.studies.drafts import is_preview
from server.studies.service import public_view

PREFIX = "/api/v1"
router = APIRouter(prefix=PREFIX, tags=["participant"])


class JSONBytes(JSONResponse):
    """A JSON body serialised by orjson, with no validation pass (FastAPI's JSONBytes is deprecated).
    A JSONResponse, so that the OpenAPI document shows the route's response model."""

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content)


# The two routes every participant calls over and over (``add_loop_routes``). They answer with
# orjson directly (their payloads are plain JSON already: no re-validation), and read the
# database and the token from the request itself instead of through dependencies (see
# AUTHORIZATION_HEADER).
async def get_task(request: Request) -> JSONBytes:
    """The next thing to do: a task, a wait with a retry hint, the questionnaire, or done."""
    return await _as_participant(request, next_task)


async def post_response(body: ResponseRequest, request: Request) -> JSONBytes:
    """A guess for a task. Resending the same ``response_id`` is harmless."""
    return await _as_participant(request, partial(submit_response, body=body), committed=answer_stored)


def add_loop_routes(app: FastAPI) -> None:
    """``get_task`` and ``post_response`` on the app itself, to be added before any router is
    included: routes are matched in order, and FastAPI matches an included router's routes
    through a layer of its own, twice a request (benchmarks/README.md, session 10)."""
    app.add_api_route(
        f"{PREFIX}/participant/task", get_task, methods=["GET"], tags=["participant"], response_class=JSONBytes,
        response_model=NextTask, responses=errors(401, 410), openapi_extra=AUTHORIZATION_HEADER,
    )  # fmt: skip
    app.add_api_route(
        f"{PREFIX}/participant/responses", post_response, methods=["POST"], tags=["participant"],
        response_class=JSONBytes, response_model=Ack, responses=errors(400, 401, 403, 404, 409, 410),
        openapi_extra=AUTHORIZATION_HEADER,
    )  # fmt: skip


async def _as_participant(
    request: Request, serve: Callable[..., dict[str, Any]], *, committed: Callable[[Any], None] | None = None
) -> JSONBytes:
    """``serve(session, token=..., now=...)`` for the request's token, as one unit of work (``serve``
    authenticates the token itself, in the statement that reads what it needs first)."""
    token = bearer(request.headers.get("authorization"))
    now = utcnow()  # the request's moment: a wait for the write lock is not the participant's
    return JSONBytes(await database(request).run(partial(serve, token=token, now=now), committed=committed))


@router.get("/studies/{slug}", response_model=PublicStudy, responses=errors(404))
def public_study(slug: str, db: DatabaseDep) -> dict[str, Any]:
    """What a participant sees before joining: title, consent and instructions."""
    with db.read() as session:
        return public_view(session, slug)


@router.post(
    "/studies/{slug}/participants", response_model=JoinAnswer, responses=errors(400, 403, 404, 409, 410, 429)
)
def join_study(
    slug: str, body: JoinRequest, *, request: Request, db: DatabaseDep, token: TokenDep
) -> dict[str, Any]:
    """Join (after consent). The same PROLIFIC_PID again resumes, never duplicates, but only
    for the same attempt: the first join's SESSION_ID, or a token of that participation
    in the Authorization header (409 attempt_mismatch otherwise). Joins and refusals are
    rate-limited per client address and per study (429 rate_limited, with Retry-After), but for a
    valid preview link's: the researcher's own pilots (previews, pilot bots) take no real place."""
    settings: Settings = request.app.state.settings
    # a preview link's participant is a pilot (403 invalid_preview for a token that is not valid)
    pilot = is_preview(settings.admin_token, slug=slug, token=body.preview)
    if not pilot:
        rates: JoinRates = request.app.state.join_rates
        client = request.client
        rates.count(consent=body.consent, address=client.host if client else None, slug=slug)
    with db.transaction() as session:
        return join(session, slug=slug, request=body, token=token, now=utcnow(),
                    hold_seconds=settings.join_hold_seconds, pilot=pilot)  # fmt: skip


@router.post("/participant/questionnaire", response_model=Stored, responses=errors(400, 401, 410))
def post_questionnaire(body: QuestionnaireRequest, *, db: DatabaseDep, token: TokenDep) -> dict[str, Any]:
    with db.transaction() as session:
        return answer_questionnaire(session, participant=_participant_row(session, token), body=body)


@router.post("/participant/withdraw", response_model=Withdrawn, responses=errors(401, 410))
def post_withdraw(db: DatabaseDep, token: TokenDep) -> dict[str, Any]:
    """Withdraw: every answer is deleted, every token of the participation revoked (each later
    request with one is answered 410 withdrawn); learning that used the answers is flagged."""
    with db.transaction() as session:
        return withdraw(session, participant=_participant_row(session, token), now=utcnow())


def _participant_row(session: Session, token: str | None) -> Participant:
    """The authenticated participant's row, for the routes that change it through the ORM."""
    participant = session.get(Participant, authenticate(session, token).id)
    assert participant is not None
    return participant
