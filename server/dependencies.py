"""FastAPI dependencies: the database, bearer tokens, the admin check."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, Header, Request

from server.db import Database
from server.errors import ApiError
from server.settings import Settings


# Dependencies are ``async def``: FastAPI runs a plain ``def`` dependency in its thread
# pool, and two thread hops per request cost the participant loop more than its queries.
async def get_db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


async def app_settings(request: Request) -> Settings:
    """The settings this app was created with (``server.settings.get_settings`` reads the environment)."""
    settings: Settings = request.app.state.settings
    return settings


async def bearer_token(authorization: Annotated[str | None, Header()] = None) -> str | None:
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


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
