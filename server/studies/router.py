"""Experimenter routes, behind the admin token."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Path, Query
from fastapi.responses import JSONResponse
from fastapi.responses import Response as HttpResponse

from server.api import errors
from server.dependencies import AdminDep, DatabaseDep, app_settings
from server.enums import StudyState
from server.export.schemas import CSV, ZIP
from server.export.service import export_json, export_zip, payments_table, to_csv
from server.limits import MAX_INT32
from server.models import utcnow
from server.participants.schemas import Withdrawn
from server.participants.withdrawal import withdraw
from server.runs.schemas import RunDetail
from server.settings import Settings
from server.studies.answers import Created, StoredStudyConfig, StudyProgress, StudyStatus, StudySummary
from server.studies.configs_schema import StudyConfig
from server.studies.drafts import (
    DuplicateRequest,
    PreviewLink,
    duplicate,
    launch,
    preview_url,
    replace_config,
    study_links,
)
from server.studies.service import (
    create_study_in_parts,
    get_study,
    list_studies,
    participant_of,
    progress,
    run_detail,
    set_status,
)

router = APIRouter(prefix="/api/v1/admin", tags=["experimenter"])
SettingsDep = Annotated[Settings, Depends(app_settings)]


class ZipResponse(HttpResponse):
    media_type = "application/zip"


class CsvResponse(HttpResponse):
    media_type = "text/csv"


@router.post("/studies", status_code=201, response_model=Created, responses=errors(400, 401, 409))
def post_study(
    config: Annotated[StudyConfig, Body()], *, db: DatabaseDep, _: AdminDep, draft: bool = False
) -> dict[str, Any]:
    """Create a study from its JSON config (learning or judgement): active at once, or with
    ``draft=true`` a draft (its config can change; only preview links join it until launched)."""
    status = StudyState.DRAFT if draft else StudyState.ACTIVE
    return create_study_in_parts(db, config=config, now=utcnow(), status=status)


@router.put("/studies/{slug}/config", response_model=Created, responses=errors(400, 401, 404, 409))
def put_config(
    slug: str, config: Annotated[StudyConfig, Body()], *, db: DatabaseDep, _: AdminDep
) -> dict[str, Any]:
    """Replace a draft's config (validated as at creation; its learners and snippets built
    again, its preview participants deleted). A launched study answers 409 launched."""
    return replace_config(db, slug=slug, config=config, now=utcnow())


@router.post("/studies/{slug}/duplicate", status_code=201, response_model=Created,
             responses=errors(400, 401, 404, 409))  # fmt: skip
def post_duplicate(
    slug: str, *, db: DatabaseDep, _: AdminDep, body: Annotated[DuplicateRequest | None, Body()] = None
) -> dict[str, Any]:
    """A new draft with this study's config, under ``slug`` (default ``<slug>-v2``, ``-v3``, ...)."""
    return duplicate(db, slug=slug, new_slug=body.slug if body else None, now=utcnow())


@router.post("/studies/{slug}/launch", response_model=StudyStatus, responses=errors(401, 404, 409))
def post_launch(slug: str, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """A draft made active: it takes participants, and its config no longer changes (409 if not a draft)."""
    return launch(db, slug=slug)


@router.post("/studies/{slug}/preview", response_model=PreviewLink, responses=errors(401, 404))
def post_preview(slug: str, *, db: DatabaseDep, _: AdminDep, settings: SettingsDep) -> dict[str, Any]:
    """A link that opens the study (draft or active) as a pilot participant with a generated test id."""
    with db.read() as session:
        get_study(session, slug)
    return {"url": preview_url(settings.public_url, slug=slug, secret=settings.admin_token)}


@router.get("/studies", response_model=list[StudySummary], responses=errors(401))
def get_studies(db: DatabaseDep, _: AdminDep) -> list[dict[str, Any]]:
    with db.read() as session:
        return list_studies(session)


# Unset fields stay out: a judgement study's progress has no "runs" key (not a null one).
@router.get(
    "/studies/{slug}",
    response_model=StudyProgress,
    response_model_exclude_unset=True,
    responses=errors(401, 404),
)
def get_progress(slug: str, *, db: DatabaseDep, _: AdminDep, settings: SettingsDep) -> dict[str, Any]:
    """Live progress: participants by status, snippets, each run's episode, step and curve;
    ``links``: the participant link and the Prolific study URL."""
    with db.read() as session:
        answer = progress(session, slug=slug, now=utcnow())
    return {**answer, "links": study_links(settings.public_url, slug)}


@router.get("/studies/{slug}/config", response_model=StoredStudyConfig, responses=errors(401, 404))
def get_config(slug: str, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.read() as session:
        return get_study(session, slug).config


@router.post("/studies/{slug}/pause", response_model=StudyStatus, responses=errors(401, 404))
def pause(slug: str, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.transaction() as session:
        return set_status(session, slug=slug, status=StudyState.PAUSED)


@router.post("/studies/{slug}/resume", response_model=StudyStatus, responses=errors(401, 404))
def resume(slug: str, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.transaction() as session:
        return set_status(session, slug=slug, status=StudyState.ACTIVE)


@router.get("/studies/{slug}/runs/{run_id}", response_model=RunDetail, responses=errors(401, 404))
def get_run(
    slug: str, *, run_id: Annotated[int, Path(ge=1, le=MAX_INT32)], db: DatabaseDep, _: AdminDep
) -> dict[str, Any]:
    """A run with its current greedy trajectory."""
    with db.read() as session:
        return run_detail(session, slug=slug, run_id=run_id)


@router.get(
    "/studies/{slug}/export",
    response_model=None,
    response_class=ZipResponse,
    responses={
        200: {
            "description": "The CSV tables in a zip, or (format=json) the same tables as JSON.",
            "content": {**ZIP, "application/json": {"schema": {"type": "object"}}},
        },
        **errors(401, 404, json_route=False),
    },
)
def get_export(
    slug: str,
    *,
    db: DatabaseDep,
    _: AdminDep,
    format: Annotated[str, Query(pattern="^(zip|json)$")] = "zip",
    include_pilot: bool = False,
) -> HttpResponse:
    """Everything as tidy CSV files in a zip (default) or as JSON. Identities are not in it."""
    with db.read() as session:
        if format == "json":
            return JSONResponse(export_json(session, slug=slug, include_pilot=include_pilot))
        data = export_zip(session, slug=slug, include_pilot=include_pilot)
    return HttpResponse(
        data,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{slug}-export.zip"'},
    )


@router.get(
    "/studies/{slug}/payments",
    response_class=CsvResponse,
    responses={
        200: {"description": "One row per participant.", "content": CSV},
        **errors(401, 404, json_route=False),
    },
)
def get_payments(slug: str, *, db: DatabaseDep, _: AdminDep, include_pilot: bool = False) -> HttpResponse:
    """Platform ids, status and completion receipt per participant (CSV), to approve payments."""
    with db.read() as session:
        csv = to_csv(payments_table(session, slug=slug, include_pilot=include_pilot))
    return HttpResponse(
        csv,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{slug}-payments.csv"'},
    )


@router.post(
    "/studies/{slug}/participants/{participant_id}/withdraw",
    response_model=Withdrawn,
    responses=errors(401, 404),
)
def withdraw_participant(
    slug: str,
    *,
    participant_id: Annotated[str, Path(max_length=32, pattern=r"^[A-Za-z0-9_-]+$")],
    db: DatabaseDep,
    _: AdminDep,
) -> dict[str, Any]:
    """Withdraw a participant on their request."""
    with db.transaction() as session:
        participant = participant_of(session, slug=slug, public_id=participant_id)
        return withdraw(session, participant=participant, now=utcnow())
