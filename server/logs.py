"""The server's logs: one line per request (``RequestLog``), as readable text or as JSON
(``log_config``), for uvicorn to install in every worker process.

A request's line says what an operator needs and nothing a participant or the experimenter
would not want written down: the method, the route's path template (``/s/{slug}``; the raw
path when no route matched), the status, the time taken and the client's address. Never a
header (the bearer tokens), a body (the answers) or the query string.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

import orjson
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.metrics import UNMATCHED, observe_request

#: The request log's logger; INFO lines, so ``--log-level warning`` (the default) turns it off.
REQUEST_LOGGER = "legibility.requests"
#: A path no route matched is the client's to choose: no more than this much of it is logged.
MAX_LOGGED_PATH = 200
LOG_FORMATS = ("text", "json")


class RequestLog:
    """Every HTTP request timed once, when the app has finished answering it: its duration
    goes to the metrics' histogram by route template (``server.metrics``), and, when the
    logger's level lets INFO through, one log line.

    It wraps the whole app and sits inside uvicorn's proxy-headers layer, so
    ``scope["client"]`` is already the participant's address when the request came through a
    trusted proxy."""

    def __init__(self, app: ASGIApp, logger: logging.Logger | None = None) -> None:
        self.app = app
        self.log = logger or logging.getLogger(REQUEST_LOGGER)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500  # what the client gets if the app raises before answering

        async def timed_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, timed_send)
        finally:
            seconds = time.perf_counter() - start
            template = route_template(scope)
            observe_request(template or UNMATCHED, method=scope["method"], status=status, seconds=seconds)
            if self.log.isEnabledFor(logging.INFO):
                client = scope.get("client")
                # one dict, one logging call: the text line formats it, the JSON line is it
                self.log.info(
                    "%(client)s %(method)s %(path)s %(status)d %(duration_ms).1fms",
                    {
                        "method": scope["method"],
                        "path": template or scope["path"][:MAX_LOGGED_PATH],
                        "status": status,
                        "duration_ms": round(seconds * 1000, 2),
                        "client": client[0] if client else "-",
                    },
                )


def route_template(scope: Scope) -> str | None:
    """The route template a request was answered by (``/api/v1/admin/studies/{slug}``), or
    where the static files that answered it are mounted; None when nothing matched. Never the
    raw path: the metrics' label values stay as few as the routes."""
    route = scope.get("route")  # set by the router on the scope once a route matched
    if route is not None:
        return str(route.path)
    if "endpoint" in scope:  # a mount (static files): where it is mounted
        return str(scope.get("root_path")) or None
    return None


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger and message, and a request line's fields
    (``RequestLog`` passes them as the record's one mapping argument)."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        if isinstance(record.args, dict):
            line.update(record.args)
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return orjson.dumps(line, default=str).decode()  # orjson: one line a request (benchmarks/request_log.py)


def log_config(level: int, log_format: str) -> dict[str, Any]:
    """uvicorn's logging configuration with the request log beside its loggers, and every
    line (uvicorn's own, the app's, the request log's) as JSON when ``log_format`` is json.
    uvicorn applies it (``logging.config.dictConfig``) in each worker process."""
    from uvicorn.config import LOGGING_CONFIG

    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {LOG_FORMATS}, not {log_format!r}")
    config: dict[str, Any] = json.loads(json.dumps(LOGGING_CONFIG))  # a deep copy
    if log_format == "json":
        config["formatters"] = {name: {"()": f"{__name__}.JsonFormatter"} for name in config["formatters"]}
    config["loggers"][REQUEST_LOGGER] = {"handlers": ["default"], "level": level, "propagate": False}
    # the app's own loggers (e.g. legibility.worker) in the same format, to the same stream
    config["root"] = {"handlers": ["default"], "level": level}
    return config
