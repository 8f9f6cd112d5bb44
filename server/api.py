"""What every route shares: the pydantic bases of requests (``Checked``, ``Strict``) and of
answers (``Answer``), the error body every refusal has and ``errors()``, its OpenAPI entry.

The OpenAPI document at /openapi.json declares every answer and every refusal a route can
give (checked by schemathesis); each domain's ``schemas.py`` builds on these bases.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


def _check_text(value: Any, where: str = "") -> None:
    """Strings the databases cannot store (NUL; lone surrogates are not UTF-8) are refused."""
    if isinstance(value, str):
        if "\x00" in value:
            raise ValueError(f"{where}contains a NUL character")
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError(f"{where}is not valid Unicode (a lone surrogate)") from None
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_text(key, where)
            _check_text(item, where)
    elif isinstance(value, list | tuple):
        for item in value:
            _check_text(item, where)


class Checked(BaseModel):
    """Strict types (no "yes" for true, no "0" for 0), finite floats, storable strings."""

    model_config = ConfigDict(strict=True, allow_inf_nan=False)

    @field_validator("*", mode="after")
    @classmethod
    def _storable_text(cls, value: Any) -> Any:
        _check_text(value)
        return value


class Strict(Checked):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class Answer(BaseModel):
    # A field a route adds before its model does is passed on, never silently dropped.
    model_config = ConfigDict(extra="allow")


class FieldError(Answer):
    field: str
    message: str


class ErrorBody(Answer):
    """Every refusal: a machine-readable ``error`` and a message naming the problem."""

    error: str
    message: str
    errors: list[FieldError] | None = Field(None, description="422: every invalid field.")


_ERROR_TEXT = {
    400: "Malformed request",
    401: "No valid token",
    403: "Not yours",
    404: "Not found",
    409: "Conflicts with the current state",
    410: "Gone: the task's lease ran out, or the participant withdrew (error withdrawn)",
    413: "Body too large for this route",
    422: "Invalid request",
    429: "Too many joins or refusals from this address or for this study: retry after Retry-After seconds",
    503: "Busy, or the database cannot be written or reached (storage_unavailable): retry after Retry-After seconds",
}


def errors(*codes: int, json_route: bool = True) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these refusals (413 and 503 can answer any request).

    Routes that answer a file (``json_route=False``) name the JSON media type of their
    refusals explicitly: FastAPI would document them in the file's media type.
    """
    if json_route:
        return {
            code: {"model": ErrorBody, "description": _ERROR_TEXT[code]}
            for code in sorted({*codes, 413, 422, 503})
        }
    content = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    return {
        code: {"description": _ERROR_TEXT[code], "content": content}
        for code in sorted({*codes, 413, 422, 503})
    }


class Health(Answer):
    status: Literal["ok"]


class Ready(Answer):
    status: Literal["ready"]
