"""The FastAPI application."""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.db import Database
from server.errors import ApiError
from server.routers import admin, participant
from server.settings import Settings, get_settings
from server.worker import BackgroundWorker

WEB = Path(__file__).resolve().parents[1] / "web"

#: The pages load only their own files: no CDN, no inline script.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)


class SecurityHeaders:
    """Content-Security-Policy on the pages, no caching of API answers (a plain ASGI
    middleware: Starlette's BaseHTTPMiddleware costs more per request)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        extra: list[tuple[bytes, bytes]] = []
        if path == "/" or path.startswith(("/s/", "/admin", "/static/")):
            extra = [
                (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
                (b"x-content-type-options", b"nosniff"),
                (b"referrer-policy", b"no-referrer"),
            ]
        elif path.startswith("/api/"):
            extra = [(b"cache-control", b"no-store")]

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start" and extra:
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _field(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    # pydantic puts the union member's tag (e.g. "learning") in the location
    parts = [p for p in parts if p not in ("learning", "judgement")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


def install_error_handlers(app: FastAPI) -> None:
    """Every refusal as JSON ``{"error": ..., "message": ...}`` (422s also list the fields)."""

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(
            status_code=exc.status, content={"error": exc.error, "message": exc.message, **exc.extra}
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for err in exc.errors():
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            errors.append({"field": _field(tuple(err.get("loc", ()))), "message": msg})
        first = errors[0] if errors else {"field": "body", "message": "invalid"}
        # model-level checks already name their field in the message
        message = first["message"] if first["field"] == "body" else f"{first['field']}: {first['message']}"
        return JSONResponse(
            status_code=422,
            content={
                "error": "invalid_request",
                "message": message,
                "errors": errors,
            },
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            status_code=exc.status_code,
            content={"error": "http_error", "message": str(exc.detail)},
            headers=getattr(exc, "headers", None),
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Requests allocate many short-lived ORM objects: move what start-up built
        # out of the collector's way and collect the young generation less often.
        gc.freeze()
        gc.set_threshold(20_000, 20, 50)
        app.state.db = Database(settings.database_url)
        worker = (
            BackgroundWorker(app.state.db, settings.worker_interval) if settings.background_worker else None
        )
        if worker:
            worker.start()
        try:
            yield
        finally:
            if worker:
                worker.stop()
            app.state.db.dispose()

    app = FastAPI(
        title="Legibility study server",
        description="Participants' goal guesses train learners live; simulated observers substitute for them.",
        version="0.1.0",
        lifespan=lifespan,
    )
    app.state.settings = settings
    install_error_handlers(app)
    app.include_router(participant.router)
    app.include_router(admin.router)

    @app.get("/api/v1/health", tags=["meta"])
    def health() -> dict[str, str]:
        return {"status": "ok"}

    # ------------------------------------------------------------- web pages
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

    app.add_middleware(SecurityHeaders)
    return app
