"""Errors of the command line and of the API (the API answers them as JSON, see ``server.app``).

Nothing web-related is imported here: the command line loads this module on
every run, FastAPI only when it serves.
"""

from __future__ import annotations

from typing import Any


class CliError(Exception):
    """A user error on the command line: printed as one line, exit status 2."""


class ApiError(Exception):
    """A refused request; raising it rolls the transaction back."""

    def __init__(
        self, status: int, error: str, message: str, *, headers: dict[str, str] | None = None, **extra: Any
    ) -> None:
        super().__init__(message)
        self.status = status
        self.error = error
        self.message = message
        self.headers = headers
        """Of the answer (a 429's ``Retry-After``)."""
        self.extra = extra


def not_found(what: str) -> ApiError:
    return ApiError(404, "not_found", f"{what} not found")
