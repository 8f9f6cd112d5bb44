"""The FastAPI application."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from server.db import Database
from server.errors import install_error_handlers
from server.routers import admin, participant
from server.settings import Settings, get_settings
from server.worker import BackgroundWorker


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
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

    return app
