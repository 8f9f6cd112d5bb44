"""The participant loop's two routes, answered in front of the FastAPI app.

``GET /api/v1/participant/task`` and ``POST /api/v1/participant/responses`` are what every
participant calls over and over. Through FastAPI they cost ~75 µs a request before and
after the unit of work: routing over every route, solving the request's parameters,
Starlette's exception layers, FastAPI's telemetry and body-limit middlewares, the app's
``Edge`` middleware and a response object (``benchmarks/README.md``, "The participant
loop's HTTP edge"). Here plain ASGI code answers them: the bearer token by ``bearer()``,
the body by pydantic's JSON parser, the same service functions through ``Database.run`` as
the routes in ``router.py``, the answer serialised by orjson. The routes stay declared there
(the OpenAPI document, and the app without this loop: ``create_app(participant_loop=False)``).

The answers are the routes' own, by construction:

- a request this loop is not sure of goes to the app unchanged, its body replayed, and
  FastAPI answers it: no body, a content type other than plain JSON, a body pydantic's JSON
  parser refuses (a 422 names the problem as FastAPI's parser sees it), a declared or
  streamed body over the route's limit (the ``Edge`` middleware's 413), a disconnect;
- an exception of the unit of work (a refusal, a race, a busy database, a bug) goes through
  the app's own exception handlers, middlewares and 500 handler (``server.app.refusal_stack``);
- an answer carries the security headers ``Edge`` gives its path.

Not done here: FastAPI's native OpenTelemetry (not configured by this project).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import orjson
from fastapi import FastAPI
from pydantic import ValidationError
from sqlalchemy.orm import Session
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.dependencies import bearer
from server.edge import body_limit, declared_fits, security_headers
from server.metrics import answer_stored
from server.models import utcnow
from server.participants.schemas import ResponseRequest
from server.participants.service import authenticate, next_task, submit_response

TASK_PATH = "/api/v1/participant/task"
RESPONSES_PATH = "/api/v1/participant/responses"
#: The spellings of a JSON body's content type common enough to check here; FastAPI parses
#: every ``application/json`` and ``application/*+json`` the same way, and answers the rest.
JSON_TYPES = frozenset({b"application/json", b"application/json; charset=utf-8"})
#: The scope key under which the refusal stack finds the exception to answer.
REFUSAL = "legibility.refusal"
_CONTENT_TYPE = (b"content-type", b"application/json")


class Route(Protocol):
    async def __call__(self, scope: Scope, *, receive: Receive, send: Send) -> None: ...


class ParticipantLoop:
    """The two routes. ``fallback`` is the app behind them; ``refusals`` builds (once, at
    the first exception) the app's answer to an exception a unit of work raised."""

    def __init__(self, app: FastAPI, *, fallback: ASGIApp, refusals: Callable[[], ASGIApp]) -> None:
        self.app = app
        self.fallback = fallback
        self._build_refusals = refusals
        self._refusals: ASGIApp | None = None
        self.routes: dict[tuple[str, str], Route] = {
            ("GET", TASK_PATH): self.task,
            ("POST", RESPONSES_PATH): self.respond,
        }
        # the Edge middleware's values for these two paths, computed once
        self._task_headers = security_headers(TASK_PATH)
        self._task_limit = body_limit(TASK_PATH)
        self._responses_headers = security_headers(RESPONSES_PATH)
        self._responses_limit = body_limit(RESPONSES_PATH)

    def route(self, scope: Scope) -> Route | None:
        """The route answering this HTTP request here; None: the app answers it."""
        if scope.get("root_path"):
            return None  # the app's router strips a root path first
        return self.routes.get((scope["method"], scope["path"]))

    async def task(self, scope: Scope, *, receive: Receive, send: Send) -> None:
        authorization, _, declared = _headers(scope)
        if not declared_fits(declared, self._task_limit):
            await self.fallback(scope, receive, send)
            return
        token = bearer(_text(authorization))
        now = utcnow()  # the request's moment: a wait for the write lock is not the participant's

        def work(session: Session) -> dict[str, Any]:
            return next_task(session, participant=authenticate(session, token), now=now)

        await self._answer(scope, work, receive=receive, send=send, headers=self._task_headers)

    async def respond(self, scope: Scope, *, receive: Receive, send: Send) -> None:
        authorization, content_type, declared = _headers(scope)
        if content_type not in JSON_TYPES or not declared_fits(declared, self._responses_limit):
            await self.fallback(scope, receive, send)
            return
        messages, raw = await _read_body(receive, limit=self._responses_limit)
        body = _parse(raw)
        if body is None:
            await self.fallback(scope, _replaying(messages, receive), send)
            return
        token = bearer(_text(authorization))
        now = utcnow()  # the request's moment: a wait for the write lock is not the participant's

        def work(session: Session) -> dict[str, Any]:
            return submit_response(session, participant=authenticate(session, token), body=body, now=now)

        await self._answer(scope, work, receive=receive, send=send, headers=self._responses_headers,
                           committed=answer_stored)  # fmt: skip

    async def _answer(
        self,
        scope: Scope,
        work: Callable[[Session], dict[str, Any]],
        *,
        receive: Receive,
        send: Send,
        headers: tuple[tuple[bytes, bytes], ...],
        committed: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        try:
            body = orjson.dumps(await self.app.state.db.run(work, committed=committed))
        except Exception as exc:
            scope[REFUSAL] = exc
            await self.refusals()(scope, receive, send)
            return
        # what the route's JSONResponse and the Edge middleware send, in their order
        start = [(b"content-length", str(len(body)).encode()), _CONTENT_TYPE, *headers]
        await send({"type": "http.response.start", "status": 200, "headers": start})
        await send({"type": "http.response.body", "body": body})

    def refusals(self) -> ASGIApp:
        if self._refusals is None:
            self._refusals = self._build_refusals()
        return self._refusals


def _headers(scope: Scope) -> tuple[bytes | None, bytes | None, bytes | None]:
    """Authorization and Content-Type (the first of each, as Starlette's ``Headers.get``) and
    Content-Length (the last, as the ``Edge`` middleware reads it)."""
    authorization = content_type = declared = None
    for name, value in scope["headers"]:
        if name == b"authorization":
            authorization = value if authorization is None else authorization
        elif name == b"content-type":
            content_type = value if content_type is None else content_type
        elif name == b"content-length":
            declared = value
    return authorization, content_type, declared


def _text(value: bytes | None) -> str | None:
    return None if value is None else value.decode("latin-1")  # as Starlette decodes headers


async def _read_body(receive: Receive, *, limit: int) -> tuple[list[Message], bytes | None]:
    """The request's messages as received, and its body: None if the request ended without
    one (a disconnect) or ran over ``limit``, which the app then answers."""
    messages: list[Message] = []
    size = 0
    more = True
    while more:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request":
            return messages, None
        size += len(message.get("body", b""))
        if size > limit:
            return messages, None
        more = message.get("more_body", False)
    if len(messages) == 1:
        return messages, messages[0].get("body", b"")
    return messages, b"".join(m.get("body", b"") for m in messages)


def _parse(raw: bytes | None) -> ResponseRequest | None:
    """The body, if pydantic's JSON parser accepts it. What it accepts, FastAPI's
    ``json.loads`` and validation accept as the same values; what it refuses goes to FastAPI,
    whose answer (a 422 of its own wording; or an acceptance: it also reads UTF-16 and a BOM)
    is the route's."""
    if not raw:
        return None
    try:
        return ResponseRequest.model_validate_json(raw)
    except ValidationError:
        return None


def _replaying(messages: list[Message], receive: Receive) -> Receive:
    """``receive`` as if nothing had been read from it yet."""
    pending = deque(messages)

    async def replay() -> Message:
        return pending.popleft() if pending else await receive()

    return replay
