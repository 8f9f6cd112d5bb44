"""Experimenter routes, behind the admin token."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Path, Query
from fastapi.responses import Response as HttpResponse
from sqlalchemy import select

from server.deps import AdminDep, DatabaseDep
from server.errors import not_found
from server.export import export_json, export_zip, payments_table, to_csv
from server.models import Participant, utcnow
from server.participation import withdraw
from server.schemas import MAX_INT32, StudyConfig
from server.studies import create_study, get_study, list_studies, progress, run_detail, set_status

router = APIRouter(prefix="/api/v1/admin", tags=["experimenter"])


@router.post("/studies", status_code=201)
def post_study(config: Annotated[StudyConfig, Body()], db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """Create a study from its JSON config (learning or judgement)."""
    with db.transaction() as session:
        study = create_study(session, config=config, now=utcnow())
        return {
            "slug": study.slug,
            "kind": study.kind,
            "status": study.status,
            "completion_code": study.completion_code,
        }


@router.get("/studies")
def get_studies(db: DatabaseDep, _: AdminDep) -> list[dict[str, Any]]:
    with db.transaction() as session:
        return list_studies(session)


@router.get("/studies/{slug}")
def get_progress(slug: str, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """Live progress: participants by status, snippets, each run's episode, step and curve."""
    with db.transaction() as session:
        return progress(session, slug=slug, now=utcnow())


@router.get("/studies/{slug}/config")
def get_config(slug: str, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.transaction() as session:
        return get_study(session, slug).config


@router.post("/studies/{slug}/pause")
def pause(slug: str, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.transaction() as session:
        return set_status(session, slug=slug, status="paused")


@router.post("/studies/{slug}/resume")
def resume(slug: str, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    with db.transaction() as session:
        return set_status(session, slug=slug, status="active")


@router.get("/studies/{slug}/runs/{run_id}")
def get_run(slug: str, run_id: Annotated[int, Path(ge=1, le=MAX_INT32)], db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """A run with its current greedy trajectory."""
    with db.transaction() as session:
        return run_detail(session, slug=slug, run_id=run_id)


@router.get("/studies/{slug}/export", response_model=None)
def get_export(
    slug: str,
    db: DatabaseDep,
    _: AdminDep,
    format: Annotated[str, Query(pattern="^(zip|json)$")] = "zip",
    include_pilot: bool = False,
) -> HttpResponse | dict[str, Any]:
    """Everything as tidy CSV files in a zip (default) or as JSON. Identities are not in it."""
    with db.transaction() as session:
        if format == "json":
            return export_json(session, slug=slug, include_pilot=include_pilot)
        data = export_zip(session, slug=slug, include_pilot=include_pilot)
    return HttpResponse(
        data,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{slug}-export.zip"'},
    )


@router.get("/studies/{slug}/payments")
def get_payments(slug: str, db: DatabaseDep, _: AdminDep, include_pilot: bool = False) -> HttpResponse:
    """Platform ids, status and completion receipt per participant (CSV), to approve payments."""
    with db.transaction() as session:
        csv = to_csv(payments_table(session, slug=slug, include_pilot=include_pilot))
    return HttpResponse(
        csv,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{slug}-payments.csv"'},
    )


@router.post("/studies/{slug}/participants/{participant_id}/withdraw")
def withdraw_participant(slug: str, participant_id: str, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """Withdraw a participant on their request."""
    with db.transaction() as session:
        study = get_study(session, slug)
        participant = session.scalars(
            select(Participant).where(
                Participant.study_id == study.id, Participant.public_id == participant_id
            )
        ).first()
        if participant is None:
            raise not_found(f"participant {participant_id!r}")
        return withdraw(session, participant=participant)
