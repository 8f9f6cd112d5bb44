"""The FastAPI application."""

from __future__ import annotations

import asyncio
import difflib
import gc
import re
import sqlite3
import types
import typing
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from functools import partial
from pathlib import Path
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from swagger_ui_bundle import swagger_ui_path

try:
    import psycopg
except ImportError:  # PostgreSQL is an optional extra
    psycopg = None  # type: ignore[assignment]

from server import builder
from server.api import ErrorBody, Health, Ready, errors
from server.db import Database
from server.dependencies import AdminDep, DatabaseDep
from server.edge import body_limit, declared_fits, security_headers, too_large_message
from server.enums import StudyKind
from server.errors import ApiError
from server.limits import BUSY_RETRY_SECONDS, STORAGE_RETRY_SECONDS
from server.logs import RequestLog
from server.metrics import CONTENT_TYPE, database_error, render
from server.migrate import head_revision
from server.participants import router as participant
from server.participants.rates import JoinRates
from server.readiness import not_ready_because
from server.runs.worker import BackgroundWorker
from server.settings import Settings, get_settings
from server.storage import database_trouble
from server.studies import router as admin

WEB = Path(__file__).resolve().parent / "web"


class Edge:
    """The body limit of every request and the security headers of every answer, in one
    plain ASGI layer: one pair of wrappers per request, not a pair per concern (and not
    Starlette's BaseHTTPMiddleware).

    A body over its route family's limit is refused with 413 before it is parsed: a
    declared Content-Length is checked first, and streamed bytes are counted."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        limit = body_limit(path)
        if not declared_fits(_content_length(scope), limit):
            await _too_large(limit, scope, send)
            return
        extra = security_headers(path)
        received = 0
        started = False

        async def edge_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def edge_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                if extra:
                    message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        try:
            await self.app(scope, edge_receive, edge_send)
        except BodyTooLarge:
            if started:
                raise
            await _too_large(limit, scope, send)


def _content_length(scope: Scope) -> bytes | None:
    """The declared Content-Length (the last, if sent twice), by a loop, not a dict of every header."""
    declared = None
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            declared = value
    return declared


class BodyTooLarge(StarletteHTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, too_large_message(limit))


async def _too_large(limit: int, scope: Scope, send: Send) -> None:
    body = orjson.dumps({"error": "body_too_large", "message": too_large_message(limit)})
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 413, "headers": [*headers, *security_headers(scope["path"])]})
    await send({"type": "http.response.body", "body": body})


#: The ``error`` of a refusal Starlette raises itself (no route, wrong method, ...).
HTTP_ERRORS = {404: "not_found", 405: "method_not_allowed", 413: "body_too_large"}


def _field(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    # pydantic puts the union member's tag (e.g. "learning") in the location
    parts = [p for p in parts if p not in (StudyKind.LEARNING, StudyKind.JUDGEMENT)]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


async def _api_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    content = {"error": exc.error, "message": exc.message, **exc.extra}
    if exc.status == 422 and "errors" not in content:  # every 422 lists its errors (docs/http-api.md)
        named = _NAMED_FIELD.match(exc.message)
        field, message = (named.group(1), exc.message[named.end() :]) if named else ("", exc.message)
        content["errors"] = [{"field": field, "message": message}]
    return JSONResponse(status_code=exc.status, content=content, headers=exc.headers)


#: A check's message that starts with the place it is about: ``conditions[0].guess_budget: ...``.
_NAMED_FIELD = re.compile(r"^([A-Za-z_]\w*(?:\[\d+\])*(?:\.[A-Za-z_]\w*(?:\[\d+\])*)*): ")


def _body_type(request: Request | None) -> Any:
    """The type the route's body is validated as (None when it has no single body model)."""
    route = request.scope.get("route") if request is not None else None
    params = getattr(getattr(route, "dependant", None), "body_params", None) or []
    return params[0].field_info.annotation if len(params) == 1 else None


def _step(kind: Any, part: Any) -> Any:
    """The type found at ``part`` (a field name, a list index, a union's tag) inside ``kind``."""
    while typing.get_origin(kind) is typing.Annotated:
        kind = typing.get_args(kind)[0]
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        members = [m for m in args if isinstance(m, type) and issubclass(m, BaseModel)]
        for member in members:  # the union member a tag names (its ``kind`` default), or one with the field
            if "kind" in member.model_fields and member.model_fields["kind"].default == part:
                return member
        return next((_step(m, part) for m in members if part in m.model_fields), None)
    if origin in (list, tuple) and isinstance(part, int) and args:
        return args[0]
    if origin is dict and args:
        return args[-1]
    if isinstance(kind, type) and issubclass(kind, BaseModel) and part in kind.model_fields:
        return kind.model_fields[part].annotation
    return None


def _did_you_mean(body: Any, loc: tuple[Any, ...]) -> str:
    """For an unknown field: "; did you mean <the closest known field there>?" (or nothing)."""
    kind = body
    for part in loc[1:-1] if loc and loc[0] == "body" else ():
        kind = _step(kind, part)
    while typing.get_origin(kind) is typing.Annotated:
        kind = typing.get_args(kind)[0]
    if typing.get_origin(kind) in (typing.Union, types.UnionType):  # e.g. an optional model
        models = [m for m in typing.get_args(kind) if isinstance(m, type) and issubclass(m, BaseModel)]
        kind = models[0] if len(models) == 1 else None
    if not (isinstance(kind, type) and issubclass(kind, BaseModel)) or not loc:
        return ""
    close = difflib.get_close_matches(str(loc[-1]), list(kind.model_fields), n=1)
    return f"; did you mean {close[0]}?" if close else ""


def _field_errors(exc: RequestValidationError, request: Request | None = None) -> list[dict[str, str]]:
    """Each invalid field by its place in the body (``practice[0].path``) and what is wrong; an
    unknown field's message names the closest known one at that place."""
    errors = []
    body = _body_type(request)
    for err in exc.errors():
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden" and body is not None:
            msg += _did_you_mean(body, tuple(err.get("loc", ())))
        field = _field(tuple(err.get("loc", ())))
        if err.get("type") == "json_invalid":  # its place is a character of the text, not a field
            at = err.get("loc", ("body", "?"))[-1]
            field, msg = "body", f"not valid JSON at character {at}: {err.get('ctx', {}).get('error', msg)}"
        named = _NAMED_FIELD.match(msg)
        if named and (field == "body" or msg.startswith(field)):
            # the check named the exact place already (e.g. "practice[0].path[1]: ..."); a
            # model-level check (location "body") names it only there
            field, msg = named.group(1), msg[named.end() :]
        errors.append({"field": field, "message": msg})
    return errors


async def _validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = _field_errors(exc, request)
    first = errors[0] if errors else {"field": "body", "message": "invalid"}
    # model-level checks already name their field in the message
    message = first["message"] if first["field"] == "body" else f"{first['field']}: {first['message']}"
    return JSONResponse(status_code=422, content={"error": "invalid_request", "message": message, "errors": errors})


async def _http(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    return JSONResponse(
        status_code=exc.status_code,
        content={"error": HTTP_ERRORS.get(exc.status_code, "http_error"), "message": str(exc.detail)},
        headers=getattr(exc, "headers", None),
    )


async def _conflict(_request: Request, _exc: Exception) -> JSONResponse:
    # Two requests raced for one unique row (e.g. two devices asking at once); the
    # loser changed nothing, and repeating the request gives the settled answer.
    return JSONResponse(
        status_code=409,
        content={"error": "conflict", "message": "a simultaneous request changed this; please retry"},
    )


async def _database_trouble(_request: Request, exc: Exception, *, app: FastAPI) -> JSONResponse:
    """A database that cannot take the work now (``server.storage``): 503 with Retry-After,
    busy (a lock) or storage_unavailable (a full disk, an I/O error, an unreachable server;
    logged once per episode). Any other database error is a bug: raised on (a 500)."""
    trouble = database_trouble(exc)
    database_error(trouble.kind if trouble else "other", source="request")
    if trouble is None:
        raise exc
    if trouble.kind == "busy":
        return JSONResponse(
            status_code=503,
            content={"error": "busy", "message": "the server is busy; please retry shortly"},
            headers={"Retry-After": str(BUSY_RETRY_SECONDS)},
        )
    db: Database = app.state.db  # not the request's: the participant loop's scope has no app
    db.trouble.failed(trouble)
    return JSONResponse(
        status_code=503,
        content={"error": "storage_unavailable", "message": "the study server cannot reach or write its database right now; please retry later"},
        headers={"Retry-After": str(STORAGE_RETRY_SECONDS)},
    )


#: What a database failure is raised as: SQLAlchemy's errors, and the drivers' own where the
#: group commit runs a statement on the driver (PostgreSQL's SAVEPOINT, ``server.db``).
DATABASE_ERRORS: tuple[type[Exception], ...] = (DBAPIError, PoolTimeout, sqlite3.Error) + (
    (psycopg.Error,) if psycopg is not None else ()
)


def install_error_handlers(app: FastAPI) -> None:
    """Every refusal as JSON ``{"error": ..., "message": ...}`` (422s also list the fields)."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(IntegrityError, _conflict)
    for failure in DATABASE_ERRORS:
        app.add_exception_handler(failure, partial(_database_trouble, app=app))


def _lifespan(settings: Settings) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The database (and the background worker, if set) for as long as the app serves."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Requests allocate many short-lived ORM objects: move what start-up built
        # out of the collector's way and collect the young generation less often.
        gc.freeze()
        gc.set_threshold(20_000, 20, 50)
        app.state.db = Database(settings.database_url, lock_timeout_ms=settings.lock_timeout_ms)
        head_revision()  # read the migration scripts now (~0.5 s), not in the first /ready poll
        worker = (
            BackgroundWorker(app.state.db, settings.worker_interval, loop=asyncio.get_running_loop())
            if settings.background_worker
            else None
        )
        if worker:
            worker.start()
        try:
            yield
        finally:
            if worker:  # off the loop: the worker may be waiting for a chunk the loop stores
                await asyncio.to_thread(worker.stop)
            app.state.db.dispose()

    return lifespan


def create_app(settings: Settings | None = None) -> FastAPI:
    """The study server."""
    settings = settings or get_settings()
    app = FastAPI(
        title="Legibility study server",
        description="Participants' goal guesses train learners live; simulated observers substitute for them.",
        version="0.1.0",
        lifespan=_lifespan(settings),
        docs_url=None,  # served below from local files: no CDN
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.join_rates = JoinRates(settings)
    install_error_handlers(app)
    participant.add_loop_routes(app)  # first: matched before every router's routes
    app.include_router(participant.router)
    app.include_router(admin.router)
    app.include_router(builder.router)

    @app.get("/api/v1/health", tags=["meta"], response_model=Health, responses=errors())
    def health() -> dict[str, str]:
        """Liveness: the process answers (nothing else is checked)."""
        return {"status": "ok"}

    not_ready = {"model": ErrorBody, "description": "Not ready (not_ready): the database is unreachable or "
                 "its migrations are not at head; the message says which"}  # fmt: skip

    @app.get("/api/v1/ready", tags=["meta"], response_model=Ready, responses={**errors(), 503: not_ready})
    def ready(db: DatabaseDep) -> dict[str, str]:
        """Readiness: the database answers and its migrations are at head (one query)."""
        why = not_ready_because(db=db)
        if why is not None:
            raise ApiError(503, "not_ready", why)
        return {"status": "ready"}

    # HEAD too, for the load balancers and uptime checks that probe with it: GET's status, no body.
    # Routes of their own, so that each operation keeps an operationId of its own.
    @app.head("/api/v1/health", tags=["meta"], response_class=Response, responses=errors())
    def health_head() -> Response:
        """Liveness, as GET answers it, without a body."""
        return Response()

    @app.head("/api/v1/ready", tags=["meta"], response_class=Response, responses={**errors(), 503: not_ready})
    def ready_head(db: DatabaseDep) -> Response:
        """Readiness, as GET answers it (503 not_ready), without a body."""
        ready(db)
        return Response()

    metrics_answer = {"description": "Prometheus text format", "content": {"text/plain": {"schema": {"type": "string"}}}}

    @app.get("/metrics", tags=["meta"], response_class=Response, responses={200: metrics_answer, **errors(401)})
    def metrics(db: DatabaseDep, _: AdminDep) -> Response:
        """Prometheus metrics of every worker process (docs/monitoring.md), with the admin token."""
        return Response(render(db=db), media_type=CONTENT_TYPE)

    install_pages(app)
    install_docs(app)
    app.add_middleware(Edge)
    return app


def create_served_app() -> ASGIApp:
    """What `legibility serve` runs in each uvicorn worker: the app, each request logged."""
    return RequestLog(create_app())


def install_pages(app: FastAPI) -> None:
    """The participant, landing and dashboard pages and their static files."""
    app.mount("/static", StaticFiles(directory=WEB), name="static")

    @app.get("/s/{slug}", include_in_schema=False)
    def participant_page(slug: str) -> FileResponse:
        return FileResponse(WEB / "participant.html")

    @app.get("/", include_in_schema=False)
    def landing_page() -> FileResponse:
        return FileResponse(WEB / "index.html")

    @app.get("/admin", include_in_schema=False)
    def admin_page() -> FileResponse:
        return FileResponse(WEB / "admin.html")

    @app.get("/admin/builder", include_in_schema=False)
    def builder_page() -> FileResponse:
        return FileResponse(WEB / "builder.html")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response(status_code=204)


DOCS_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>Legibility study server - API</title>
<link rel="stylesheet" href="/docs/assets/swagger-ui.css">
</head>
<body>
<div id="swagger-ui"></div>
<script src="/docs/assets/swagger-ui-bundle.js"></script>
<script src="/docs/init.js"></script>
</body>
</html>
"""
DOCS_INIT = """window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  presets: [SwaggerUIBundle.presets.apis],
  layout: "BaseLayout",
});
"""


def install_docs(app: FastAPI) -> None:
    """/docs: Swagger UI from the swagger-ui-bundle package, so it works offline and
    under a CSP without inline scripts."""
    app.mount("/docs/assets", StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(DOCS_PAGE)

    @app.get("/docs/init.js", include_in_schema=False)
    def docs_init() -> Response:
        return Response(DOCS_INIT, media_type="text/javascript")
