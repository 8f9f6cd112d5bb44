"""A study before it is launched: drafts, their config replaced, duplicates, launch, preview links
and the links a researcher gives the recruitment platform.

A draft takes no participant but those who open a preview link: a link the admin routes sign
(HMAC with the admin token), so nobody else can mark themselves a pilot to escape the analysis.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import time
from datetime import datetime
from typing import Any
from urllib.parse import urlencode

from pydantic import Field
from sqlalchemy import delete, select

from server.api import Answer, Strict
from server.db import Database
from server.enums import StudyState
from server.errors import ApiError
from server.models import Study
from server.studies.configs_schema import (
    JudgementStudyConfig,
    LearningStudyConfig,
    Slug,
    study_config,
)
from server.studies.service import create_study, create_study_in_parts, get_study, prepare_study
from server.studies.warnings import design_warnings

#: How long a preview link works.
PREVIEW_SECONDS = 7 * 86_400
#: Prolific's URL parameters, exactly as its study URL field wants them.
PROLIFIC_PARAMETERS = "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
LAUNCHED_MESSAGE = "a launched study's design cannot change; duplicate it as a draft"


class DuplicateRequest(Strict):
    slug: Slug | None = Field(None, description="The new draft's slug (default: <slug>-v2, -v3, ...).")


class PreviewLink(Answer):
    url: str = Field(description="Opens the study as a pilot participant with a generated test id.")


# ------------------------------------------------------------------ links
def study_links(public_url: str, slug: str) -> dict[str, str]:
    """The participant link, and the same with Prolific's URL parameters (its study URL)."""
    link = f"{public_url.rstrip('/')}/s/{slug}"
    return {"participant": link, "prolific": f"{link}?{PROLIFIC_PARAMETERS}"}


def _signature(secret: str, *, slug: str, expires: int, nonce: str) -> str:
    message = f"preview:{slug}:{expires}:{nonce}".encode()
    return hmac.new(secret.encode(), message, hashlib.sha256).hexdigest()[:32]


def preview_url(public_url: str, *, slug: str, secret: str, now: float | None = None) -> str:
    """A link that joins the study as a pilot participant with a fresh test id."""
    expires = int((time.time() if now is None else now) + PREVIEW_SECONDS)
    nonce = secrets.token_hex(6)
    token = f"{expires}.{nonce}.{_signature(secret, slug=slug, expires=expires, nonce=nonce)}"
    query = urlencode({
        "PROLIFIC_PID": f"preview-{secrets.token_hex(6)}", "STUDY_ID": "preview",
        "SESSION_ID": secrets.token_hex(8), "preview": token,
    })  # fmt: skip
    return f"{study_links(public_url, slug)['participant']}?{query}"


_TOKEN = re.compile(r"^(\d{1,12})\.([0-9a-f]{12})\.([0-9a-f]{32})$")


def is_preview(secret: str, *, slug: str, token: str | None, now: float | None = None) -> bool:
    """Whether a join carries a valid preview token of this study (False without one; a token
    that is not valid, or no longer, is refused: 403 invalid_preview)."""
    if token is None:
        return False
    found = _TOKEN.fullmatch(token)
    if not secret or found is None:
        raise ApiError(403, "invalid_preview", "this preview link is not valid; make a new one")
    expires, nonce, signature = int(found.group(1)), found.group(2), found.group(3)
    expected = _signature(secret, slug=slug, expires=expires, nonce=nonce)
    if not hmac.compare_digest(signature, expected):
        raise ApiError(403, "invalid_preview", "this preview link is not valid for this study; make a new one")
    if expires < (time.time() if now is None else now):
        raise ApiError(403, "invalid_preview", "this preview link has expired; make a new one")
    return True


# ------------------------------------------------------------------ drafts
def launch(db: Database, *, slug: str) -> dict[str, Any]:
    with db.transaction() as session:
        study = get_study(session, slug)
        if study.status != StudyState.DRAFT:
            raise ApiError(409, "not_a_draft", f"the study is {study.status}, not a draft: it was launched already")
        study.status = StudyState.ACTIVE
        return {"slug": study.slug, "status": study.status}


def replace_config(
    db: Database, *, slug: str, config: LearningStudyConfig | JudgementStudyConfig, now: datetime
) -> dict[str, Any]:
    """A draft's config replaced, validated as at creation, its learners and snippets built again.

    The draft is stored anew under the same slug (with the completion code it had, unless the
    config gives one): its preview participants, who tried the earlier design, go with the old one.
    """
    if config.slug != slug:
        raise ApiError(
            422, "invalid_request",
            f"slug: the config names {config.slug!r}, not {slug!r}; duplicate the study to use another slug",
        )  # fmt: skip
    with db.read() as session:
        _refuse_launched(get_study(session, slug))
    prepared = prepare_study(config)  # before the transaction: seconds for a big grid
    with db.transaction() as session:
        old = get_study(session, slug)
        _refuse_launched(old)
        code = old.completion_code
        # its runs, snippets and preview participants go with it (ON DELETE CASCADE)
        session.execute(delete(Study).where(Study.id == old.id).execution_options(synchronize_session=False))
        session.expunge_all()
        study = create_study(
            session, config=config, now=now, prepared=prepared, status=StudyState.DRAFT, completion_code=code
        )
        return {
            "slug": study.slug, "kind": study.kind, "status": study.status,
            "completion_code": study.completion_code,
            "warnings": design_warnings(session, study=study, config=config),
        }  # fmt: skip


def _refuse_launched(study: Study) -> None:
    if study.status != StudyState.DRAFT:
        raise ApiError(409, "launched", LAUNCHED_MESSAGE)


def duplicate(db: Database, *, slug: str, new_slug: str | None, now: datetime) -> dict[str, Any]:
    """A new draft with the study's config under a new slug (default ``<slug>-v2``, ``-v3``, ...)."""
    with db.read() as session:
        study = get_study(session, slug)
        config = study_config(study)
        taken = set(session.scalars(select(Study.slug).where(Study.slug.like(f"{_base(slug)[:50]}%"))))
    chosen = new_slug or next_version(slug, taken=taken)
    copy = config.model_copy(update={"slug": chosen})
    return create_study_in_parts(db, config=copy, now=now, status=StudyState.DRAFT)


def _base(slug: str) -> str:
    return re.sub(r"-v\d+$", "", slug)


def next_version(slug: str, *, taken: set[str]) -> str:
    """``pilot`` -> ``pilot-v2``; ``pilot-v2`` -> ``pilot-v3``; the first one not taken."""
    base = _base(slug)
    version = 2
    while True:
        suffix = f"-v{version}"
        candidate = base[: 63 - len(suffix)] + suffix
        if candidate not in taken:
            return candidate
        version += 1
