"""The FastAPI application."""

from __future__ import annotations

import asyncio
import gc
import re
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import IntegrityError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.errors import ServerErrorMiddleware
from starlette.middleware.exceptions import ExceptionMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from swagger_ui_bundle import swagger_ui_path

from server.api import Health, errors
from server.db import Database
from server.edge import body_limit, declared_fits, security_headers, too_large_message
from server.errors import ApiError
from server.limits import BUSY_RETRY_SECONDS
from server.participants import router as participant
from server.participants.loop import REFUSAL, ParticipantLoop
from server.participants.rates import JoinRates
from server.runs.worker import BackgroundWorker
from server.settings import Settings, get_settings
from server.studies import router as admin

WEB = Path(__file__).resolve().parent / "web"


class Edge:
    """The body limit of every request and the security headers of every answer, in one
    plain ASGI layer: one pair of wrappers per request, not a pair per concern (and not
    Starlette's BaseHTTPMiddleware, which costs more still).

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
        if not declared_fits(dict(scope.get("headers", [])).get(b"content-length"), limit):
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
    parts = [p for p in parts if p not in ("learning", "judgement")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


async def _api_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    return JSONResponse(
        status_code=exc.status, content={"error": exc.error, "message": exc.message, **exc.extra}, headers=exc.headers
    )


#: A check's message that starts with the place it is about: ``conditions[0].guess_budget: ...``.
_NAMED_FIELD = re.compile(r"^([A-Za-z_]\w*(?:\[\d+\])*(?:\.[A-Za-z_]\w*(?:\[\d+\])*)*): ")


def _field_errors(exc: RequestValidationError) -> list[dict[str, str]]:
    """Each invalid field by its place in the body (``practice[0].path``) and what is wrong."""
    errors = []
    for err in exc.errors():
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        field = _field(tuple(err.get("loc", ())))
        named = _NAMED_FIELD.match(msg)
        if named and (field == "body" or msg.startswith(field)):
            # the check named the exact place already (e.g. "practice[0].path[1]: ..."); a
            # model-level check (location "body") names it only there
            field, msg = named.group(1), msg[named.end() :]
        errors.append({"field": field, "message": msg})
    return errors


async def _validation(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = _field_errors(exc)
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


async def _busy(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, OperationalError)
    text = str(exc.orig).lower()
    if "lock" not in text and "deadlock" not in text and "busy" not in text:
        raise exc
    return JSONResponse(
        status_code=503,
        content={"error": "busy", "message": "the server is busy; please retry shortly"},
        headers={"Retry-After": str(BUSY_RETRY_SECONDS)},
    )


def install_error_handlers(app: FastAPI) -> None:
    """Every refusal as JSON ``{"error": ..., "message": ...}`` (422s also list the fields)."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(IntegrityError, _conflict)
    app.add_exception_handler(OperationalError, _busy)


def _lifespan(settings: Settings) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The database (and the background worker, if set) for as long as the app serves."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Requests allocate many short-lived ORM objects: move what start-up built
        # out of the collector's way and collect the young generation less often.
        gc.freeze()
        gc.set_threshold(20_000, 20, 50)
        app.state.db = Database(settings.database_url, lock_timeout_ms=settings.lock_timeout_ms)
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


class StudyApp(FastAPI):
    """The FastAPI app, with the participant loop's two routes answered in front of it
    (``server.participants.loop``) once ``serve_participant_loop`` is called."""

    participant_loop: ParticipantLoop | None = None

    def serve_participant_loop(self) -> None:
        self.participant_loop = ParticipantLoop(
            self, fallback=super().__call__, refusals=lambda: refusal_stack(self)
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        loop = self.participant_loop
        if loop is not None and scope["type"] == "http":
            route = loop.route(scope)
            if route is not None:
                await route(scope, receive=receive, send=send)
                return
        await super().__call__(scope, receive, send)

    def build_middleware_stack(self) -> ASGIApp:
        kinds: list[object] = [m.cls for m in self.user_middleware]
        if self.participant_loop is not None and kinds != [Edge]:
            # the loop answers with the Edge middleware's headers and limits, and nothing else
            raise RuntimeError(f"the participant loop answers as the Edge middleware alone does, not {kinds}")
        return super().build_middleware_stack()


class _RaiseRefusal:
    """The innermost app of ``refusal_stack``: raises what the unit of work raised."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        raise scope[REFUSAL]


def refusal_stack(app: FastAPI) -> ASGIApp:
    """What the app's own stack does with an exception its route raises, for the participant
    loop: the exception handlers (ExceptionMiddleware: ``install_error_handlers``) inside the
    app's middlewares (``Edge``: the security headers) inside ServerErrorMiddleware (a 500,
    and the exception raised on for the server's log), split as ``FastAPI.build_middleware_stack``
    splits them. Without FastAPI's telemetry and body-limit layers, which add nothing here."""
    handlers = {key: value for key, value in app.exception_handlers.items() if key not in (500, Exception)}
    errors = [value for key, value in app.exception_handlers.items() if key in (500, Exception)]
    stack: ASGIApp = ExceptionMiddleware(_RaiseRefusal(), handlers=handlers, debug=app.debug)
    for middleware in reversed(app.user_middleware):
        stack = middleware.cls(stack, *middleware.args, **middleware.kwargs)
    return ServerErrorMiddleware(stack, handler=errors[-1] if errors else None, debug=app.debug)


def create_app(settings: Settings | None = None, *, participant_loop: bool = True) -> FastAPI:
    """The study server. ``participant_loop=False`` leaves the participant loop's two routes
    to FastAPI too (the same answers, at ~70 µs more a request: the parity tests compare)."""
    settings = settings or get_settings()
    app = StudyApp(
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
    app.include_router(participant.router)
    app.include_router(admin.router)

    @app.get("/api/v1/health", tags=["meta"], response_model=Health, responses=errors())
    def health() -> dict[str, str]:
        return {"status": "ok"}

    install_pages(app)
    install_docs(app)
    app.add_middleware(Edge)
    if participant_loop:
        app.serve_participant_loop()
    return app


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
