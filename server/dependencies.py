"""FastAPI dependencies: the database, bearer tokens, the admin check."""

from __future__ import annotations

import secrets
from typing import Annotated, Any

from fastapi import Depends, Header, Request

from server.db import Database
from server.errors import ApiError
from server.settings import Settings


# Dependencies are ``async def``: FastAPI runs a plain ``def`` dependency in its thread
# pool, and two thread hops per request cost the participant loop more than its queries.
def database(request: Request) -> Database:
    """The app's database."""
    db: Database = request.app.state.db
    return db


async def get_db(request: Request) -> Database:
    return database(request)


async def app_settings(request: Request) -> Settings:
    """The settings this app was created with (``server.settings.get_settings`` reads the environment)."""
    settings: Settings = request.app.state.settings
    return settings


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header (None if there is none)."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


async def bearer_token(authorization: Annotated[str | None, Header()] = None) -> str | None:
    return bearer(authorization)


#: The ``authorization`` header as ``TokenDep`` documents it, for a route that reads it from
#: its ``Request`` (the participant loop, where resolving dependencies is a visible share of
#: an answer).
AUTHORIZATION_HEADER: dict[str, Any] = {
    "parameters": [
        {
            "name": "authorization", "in": "header", "required": False,
            "schema": {"anyOf": [{"type": "string"}, {"type": "null"}], "title": "Authorization"},
        }
    ]
}  # fmt: skip


async def require_admin(
    settings: Annotated[Settings, Depends(app_settings)],
    token: Annotated[str | None, Depends(bearer_token)],
) -> None:
    expected = settings.admin_token
    if not expected or not token or not secrets.compare_digest(token.encode(), expected.encode()):
        raise ApiError(401, "unauthorized", "the admin token is missing or wrong")


DatabaseDep = Annotated[Database, Depends(get_db)]
TokenDep = Annotated[str | None, Depends(bearer_token)]
AdminDep = Annotated[None, Depends(require_admin)]
