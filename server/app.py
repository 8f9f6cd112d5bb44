"""The FastAPI application."""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.db import Database
from server.errors import install_error_handlers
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
        if path.startswith(("/s/", "/admin", "/static/")):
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

    @app.get("/admin", include_in_schema=False)
    def admin_page() -> FileResponse:
        return FileResponse(WEB / "admin.html")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response(status_code=204)

    app.add_middleware(SecurityHeaders)
    return app
