"""Errors the API returns: always JSON ``{"error": ..., "message": ...}``."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException


class CliError(Exception):
    """A user error on the command line: printed as one line, exit status 2."""


class ApiError(Exception):
    """A refused request; raising it rolls the transaction back."""

    def __init__(self, status: int, error: str, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.status = status
        self.error = error
        self.message = message
        self.extra = extra


def not_found(what: str) -> ApiError:
    return ApiError(404, "not_found", f"{what} not found")


def _field(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    # pydantic puts the union member's tag (e.g. "learning") in the location
    parts = [p for p in parts if p not in ("learning", "judgement")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


def install_error_handlers(app: FastAPI) -> None:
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
