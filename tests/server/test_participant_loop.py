"""The participant loop answered in front of FastAPI (``server/participants/loop.py``) gives
exactly the answers of the FastAPI routes: a catalogue of requests, valid and not, goes to
an app with the loop and to one without it (``create_app(participant_loop=False)``), each on
its own copy of the same database, and every answer must have the same status, headers and
body (the few per-request values, a task's id and lease end, compared by their shape)."""

from __future__ import annotations

import json
import sqlite3
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.exc import IntegrityError, OperationalError

from server.app import create_app
from server.edge import body_limit
from server.migrate import upgrade
from server.settings import Settings
from tests.factories import ADMIN_TOKEN, create, learning_config

TASK = "/api/v1/participant/task"
RESPONSES = "/api/v1/participant/responses"
#: Values that differ between two databases however alike: compared by their shape.
VOLATILE = {"id", "expires_at"}


@pytest.fixture(scope="module")
def snapshot(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A migrated SQLite database with one learning study and one joined participant."""
    path = tmp_path_factory.mktemp("loop") / "snapshot.sqlite"
    upgrade(f"sqlite:///{path}")
    # one human run: one open snippet at a time, so both copies hand out the same task
    config = learning_config(conditions=[{"observer": "human", "runs": 1}], tasks_per_participant=50)
    with client_on(path, participant_loop=True) as client:
        create(client, config)
        joined = client.post(
            "/api/v1/studies/study/participants", json={"consent": True, "PROLIFIC_PID": "p1"}
        )
        token: str = joined.json()["token"]
    return path, token


@contextmanager
def client_on(path: Path, *, participant_loop: bool) -> Iterator[TestClient]:
    settings = Settings(database_url=f"sqlite:///{path}", admin_token=ADMIN_TOKEN, background_worker=False)
    app = create_app(settings, participant_loop=participant_loop)
    with TestClient(app, raise_server_exceptions=False, follow_redirects=False) as client:
        yield client


def copy_of(snapshot: Path, to: Path) -> Path:
    with sqlite3.connect(snapshot) as source, sqlite3.connect(to) as target:
        source.backup(target)
    return to


def answer_of(response: Any) -> dict[str, Any]:
    """Status, every header in order (per-request values by shape) and the body."""
    headers = [(name.decode(), value.decode("latin-1")) for name, value in response.headers.raw]
    try:
        body: Any = shape(response.json())
    except ValueError:
        body = response.content
    return {"status": response.status_code, "headers": headers, "body": body}


def shape(value: Any, key: str = "") -> Any:
    if isinstance(value, dict):
        return {k: shape(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [shape(v) for v in value]
    if key in VOLATILE and isinstance(value, str):
        return f"<{len(value)} characters>"
    return value


# ------------------------------------------------------------------ the catalogue
Context = dict[str, Any]
Request = Callable[[Context], dict[str, Any]]


def auth(ctx: Context, **headers: str) -> dict[str, str]:
    return {"authorization": f"Bearer {ctx['token']}", **headers}


def body(ctx: Context, **fields: Any) -> dict[str, Any]:
    return {"response_id": ctx["response_id"], "task_id": ctx["task_id"], "goal": 0, **fields}


def post(content: bytes | Callable[[Context], bytes], *, content_type: str | None = "application/json",
         token: bool = True, **headers: str) -> Request:  # fmt: skip
    def request(ctx: Context) -> dict[str, Any]:
        sent = {
            **(auth(ctx) if token else {}),
            **({"content-type": content_type} if content_type else {}),
            **headers,
        }
        return {"method": "POST", "url": RESPONSES, "headers": sent,
                "content": content(ctx) if callable(content) else content}  # fmt: skip

    return request


def valid(ctx: Context, **fields: Any) -> bytes:
    return json.dumps(body(ctx, **fields)).encode()


def new_id(ctx: Context) -> str:
    """A response id of its own, the same in every run of the catalogue."""
    ctx["ids"] += 1
    return f"response-{ctx['ids']:04d}"


def fresh(ctx: Context) -> bytes:
    ctx["response_id"] = new_id(ctx)
    return valid(ctx)


def get(path: str = TASK, method: str = "GET", **headers: str) -> Request:
    return lambda ctx: {"method": method, "url": path, "headers": {**auth(ctx), **headers}}


def streamed(size: int) -> Callable[[Context], Any]:
    """A chunked body (no declared length) of ``size`` bytes."""
    return lambda ctx: iter([b"{" + b" " * (size - 2), b"}"])


def chunks(content: bytes) -> list[bytes]:
    return [content[:10], content[10:20], content[20:]]


OVER = body_limit(RESPONSES) + 1  # one byte over the participant routes' limit

CATALOGUE: list[tuple[str, Request]] = [
    ("GET task", get()),
    ("GET task again: the same lease", get()),
    ("GET with a query string", get(f"{TASK}?x=1")),
    (
        "GET lowercase scheme, spaces",
        lambda ctx: {"method": "GET", "url": TASK, "headers": {"authorization": f"bearer   {ctx['token']} "}},
    ),
    ("GET no token", lambda ctx: {"method": "GET", "url": TASK}),
    (
        "GET unknown token",
        lambda ctx: {"method": "GET", "url": TASK, "headers": {"authorization": "Bearer nope"}},
    ),
    (
        "GET Basic scheme",
        lambda ctx: {"method": "GET", "url": TASK, "headers": {"authorization": "Basic eDp5"}},
    ),
    ("GET empty Bearer", lambda ctx: {"method": "GET", "url": TASK, "headers": {"authorization": "Bearer "}}),
    (
        "GET two Authorization headers: the first counts",
        lambda ctx: {
            "method": "GET",
            "url": TASK,
            "headers": [("authorization", "Bearer nope"), *auth(ctx).items()],
        },
    ),
    ("GET with a small body", lambda ctx: {**get()(ctx), "content": b"hello"}),
    ("GET declaring a body over the limit", lambda ctx: {**get()(ctx), "content": b"x" * OVER}),
    (
        "GET declaring a non-numeric length",
        lambda ctx: {**get(**{"content-length": "12x"})(ctx), "content": b"x"},
    ),
    ("GET trailing slash", get(f"{TASK}/")),
    ("HEAD task", get(method="HEAD")),
    ("POST to task", get(method="POST")),
    ("PUT task", get(method="PUT")),
    ("POST a valid answer", post(fresh)),
    ("POST it again: a duplicate", post(valid)),
    ("POST the same response_id, another goal", post(lambda ctx: valid(ctx, goal=1))),
    ("POST to an unknown task", post(lambda ctx: valid(ctx, response_id=new_id(ctx), task_id="nope"))),
    ("GET the next task", get()),
    ("POST charset=utf-8", post(fresh, content_type="application/json; charset=utf-8")),
    ("GET the next task, 2", get()),
    ("POST application/vnd.x+json", post(fresh, content_type="application/vnd.x+json")),
    ("GET the next task, 3", get()),
    ("POST Application/JSON", post(fresh, content_type="Application/JSON")),
    ("GET the next task, 4", get()),
    ("POST with a UTF-8 BOM (FastAPI reads it)", post(lambda ctx: b"\xef\xbb\xbf" + fresh(ctx))),
    ("GET the next task, 5", get()),
    ("POST in UTF-16 (FastAPI reads it)", post(lambda ctx: fresh(ctx).decode().encode("utf-16"))),
    ("GET the next task, 6", get()),
    ("POST in chunks without a length", post(lambda ctx: iter(chunks(fresh(ctx))))),
    ("POST no token", post(lambda ctx: valid(ctx, response_id=new_id(ctx)), token=False)),
    ("POST unknown token", post(valid, authorization="Bearer nope")),
    ("POST no token, invalid body", post(b"{}", token=False)),
    ("POST invalid JSON", post(b'{"response_id":')),
    ("POST empty body", post(b"")),
    ("POST empty body, no content type", post(b"", content_type=None)),
    ("POST {}", post(b"{}")),
    ("POST an extra field", post(lambda ctx: valid(ctx, extra=1))),
    ("POST goal as a string", post(lambda ctx: valid(ctx, goal="1"))),
    ("POST goal true", post(lambda ctx: valid(ctx, goal=True))),
    ("POST goal 1.0", post(lambda ctx: valid(ctx, goal=1.0))),
    ("POST goal out of range", post(lambda ctx: valid(ctx, goal=5000))),
    ("GET the next task, 7", get()),
    ("POST goal not on the screen", post(lambda ctx: valid(ctx, goal=999, response_id=new_id(ctx)))),
    ("POST a bad response_id", post(lambda ctx: valid(ctx, response_id="bad id!"))),
    ("POST a list", post(b"[]")),
    ("POST a string", post(b'"x"')),
    ("POST null", post(b"null")),
    ("POST NaN", post(lambda ctx: valid(ctx).replace(b'"goal": 0', b'"goal": 0, "response_time_ms": NaN'))),
    (
        "POST 1e400",
        post(lambda ctx: valid(ctx).replace(b'"goal": 0', b'"goal": 0, "response_time_ms": 1e400')),
    ),
    (
        "POST a raw tab in a string",
        post(lambda ctx: valid(ctx, client_shown_at="a\tb").replace(b"\\t", b"\t")),
    ),
    ("POST invalid UTF-8", post(lambda ctx: valid(ctx, client_shown_at="a").replace(b'"a"', b'"\xff"'))),
    ("POST a lone surrogate", post(lambda ctx: valid(ctx, client_shown_at="\ud800"))),
    ("POST a NUL", post(lambda ctx: valid(ctx, client_shown_at="\x00"))),
    ("POST no content type", post(valid, content_type=None)),
    ("POST text/plain", post(valid, content_type="text/plain")),
    ("POST a form", post(b"goal=1", content_type="application/x-www-form-urlencoded")),
    ("POST multipart", post(b"--x--", content_type="multipart/form-data; boundary=x")),
    ("POST declaring a body over the limit", post(b" " * OVER)),
    ("POST declaring a non-numeric length", post(b"{}", **{"content-length": "2x"})),
    ("POST streaming a body over the limit", post(streamed(OVER))),
    ("POST streaming a body at the limit", post(streamed(OVER - 1))),
    ("GET responses", get(RESPONSES)),
    ("POST responses/", lambda ctx: {**post(valid)(ctx), "url": f"{RESPONSES}/"}),
    ("POST withdraw", get("/api/v1/participant/withdraw", method="POST")),
    ("GET task after withdrawal", get()),
    ("POST after withdrawal", post(fresh)),
]


def run_catalogue(client: TestClient, token: str) -> dict[str, dict[str, Any]]:
    ctx: Context = {"token": token, "task_id": "none", "response_id": "response-0000", "ids": 0}
    answers = {}
    for name, request in CATALOGUE:
        sent = request(ctx)
        response = client.request(**sent)
        answers[name] = answer_of(response)
        if (
            sent["method"] == "GET"
            and response.status_code == 200
            and response.json().get("status") == "task"
        ):
            ctx["task_id"] = response.json()["task"]["id"]
    return answers


def test_the_loop_answers_every_request_as_the_fastapi_routes_do(snapshot, tmp_path):
    path, token = snapshot
    answers = {}
    for loop in (True, False):
        with client_on(copy_of(path, tmp_path / f"loop-{loop}.sqlite"), participant_loop=loop) as client:
            answers[loop] = run_catalogue(client, token)
    for name, _ in CATALOGUE:
        assert answers[True][name] == answers[False][name], name
    # and the catalogue reached what it names
    fast = answers[True]
    assert fast["GET task"]["body"]["status"] == "task"
    assert fast["POST a valid answer"]["body"]["duplicate"] is False
    assert fast["POST it again: a duplicate"]["body"]["duplicate"] is True
    assert all(
        fast[f"GET the next task{n}"]["body"]["status"] == "task" for n in ("", ", 2", ", 3", ", 4", ", 5")
    )
    for name in ("POST charset=utf-8", "POST with a UTF-8 BOM (FastAPI reads it)", "POST in UTF-16 (FastAPI reads it)",
                 "POST in chunks without a length"):  # fmt: skip
        assert fast[name]["status"] == 200 and fast[name]["body"]["duplicate"] is False, name
    statuses = {name: a["status"] for name, a in fast.items()}
    assert statuses["GET no token"] == statuses["POST unknown token"] == 401
    assert statuses["POST to an unknown task"] == 404
    assert "999 is not one of the 2 goals shown" in fast["POST goal not on the screen"]["body"]["message"]
    assert (
        statuses["POST declaring a body over the limit"]
        == statuses["POST streaming a body over the limit"]
        == 413
    )
    assert statuses["GET declaring a body over the limit"] == 413
    assert statuses["HEAD task"] == statuses["GET responses"] == 405
    assert statuses["GET trailing slash"] == 307
    assert statuses["POST after withdrawal"] == statuses["GET task after withdrawal"] == 410
    assert fast["GET task after withdrawal"]["body"]["error"] == "withdrawn"
    for name in (
        "POST invalid JSON",
        "POST empty body",
        "POST {}",
        "POST a lone surrogate",
        "POST NaN",
        "POST text/plain",
    ):
        assert statuses[name] == 422 and fast[name]["body"]["error"] == "invalid_request", name
    assert fast["POST invalid UTF-8"]["status"] == 400
    api_headers = dict(fast["POST a valid answer"]["headers"])
    assert api_headers["cache-control"] == "no-store" and api_headers["x-content-type-options"] == "nosniff"


# ------------------------------------------------------------------ the unit of work's errors
def failing(exc: BaseException) -> Callable[..., Any]:
    async def run(work: Any) -> Any:
        raise exc

    return run


ERRORS = {
    "conflict": IntegrityError("INSERT", {}, Exception("UNIQUE constraint failed")),
    "busy": OperationalError("UPDATE", {}, Exception("database is locked")),
    "another OperationalError": OperationalError("SELECT", {}, Exception("disk I/O error")),
    "a bug": RuntimeError("boom"),
}


@pytest.mark.parametrize("kind", ERRORS)
def test_an_error_of_the_unit_of_work_is_answered_as_the_route_answers_it(snapshot, tmp_path, kind):
    path, token = snapshot
    answers = []
    for loop in (True, False):
        with client_on(copy_of(path, tmp_path / f"loop-{loop}.sqlite"), participant_loop=loop) as client:
            task = client.get(TASK, headers={"authorization": f"Bearer {token}"}).json()
            client.app.state.db.run = failing(ERRORS[kind])
            ctx = {"token": token, "task_id": task["task"]["id"], "response_id": uuid.uuid4().hex}
            answers.append([answer_of(client.request(**request(ctx))) for request in (get(), post(valid))])
    assert answers[0] == answers[1]
    expected = {"conflict": 409, "busy": 503, "another OperationalError": 500, "a bug": 500}[kind]
    assert [a["status"] for a in answers[0]] == [expected, expected]
    if kind == "busy":
        assert dict(answers[0][1]["headers"])["retry-after"] == "1"


@pytest.mark.parametrize("loop", [True, False])
def test_a_bug_reaches_the_server_as_an_exception(snapshot, tmp_path, loop):
    """Besides the 500, the exception goes on to the server (uvicorn logs it)."""
    path, token = snapshot
    settings = Settings(
        database_url=f"sqlite:///{copy_of(path, tmp_path / 'db.sqlite')}", background_worker=False
    )
    with TestClient(create_app(settings, participant_loop=loop)) as client:
        client.app.state.db.run = failing(RuntimeError("boom"))
        with pytest.raises(RuntimeError, match="boom"):
            client.get(TASK, headers={"authorization": f"Bearer {token}"})


def test_the_openapi_document_is_the_same_with_and_without_the_loop(snapshot, tmp_path):
    path, _ = snapshot
    documents = []
    for loop in (True, False):
        with client_on(copy_of(path, tmp_path / f"loop-{loop}.sqlite"), participant_loop=loop) as client:
            documents.append(client.get("/openapi.json").content)
    assert documents[0] == documents[1]
    operations = json.loads(documents[0])["paths"]
    answer = operations[RESPONSES]["post"]
    assert answer["requestBody"]["content"]["application/json"]["schema"]["$ref"].endswith("/ResponseRequest")
    assert any(p["name"] == "authorization" for p in answer["parameters"])
    assert operations[TASK]["get"]["responses"]["200"]["content"]["application/json"]["schema"]


# ------------------------------------------------------------------ ASGI messages as a server sends them
def scope_of(method: str, path: str, headers: list[tuple[bytes, bytes]], **extra: Any) -> dict[str, Any]:
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
            "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "headers": headers, "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), **extra}  # fmt: skip


async def drive(app: Any, scope: dict[str, Any], messages: list[dict[str, Any]]) -> list[Any]:
    """What the app sends for these received messages (then a disconnect), and what it raised."""
    pending = list(messages)
    sent: list[Any] = []

    async def receive() -> dict[str, Any]:
        return pending.pop(0) if pending else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        body = message.get("body")
        sent.append({**message, "body": shape(json.loads(body))} if body else message)

    try:
        await app(scope, receive, send)
    except Exception as exc:
        sent.append(f"raised {type(exc).__name__}")
    return sent


def part(body: bytes, *, more: bool) -> dict[str, Any]:
    return {"type": "http.request", "body": body, "more_body": more}


def raw_cases(token: str, task_id: str) -> dict[str, tuple[dict[str, Any], list[dict[str, Any]]]]:
    answer = json.dumps({"response_id": "streamed-01", "task_id": task_id, "goal": 0}).encode()
    headers = [(b"authorization", f"Bearer {token}".encode()), (b"content-type", b"application/json")]
    big = b"{" + b" " * 10_000
    return {
        "a valid answer in three messages": (
            scope_of("POST", RESPONSES, headers),
            [part(answer[:5], more=True), part(answer[5:9], more=True), part(answer[9:], more=False)],
        ),
        "streamed over the limit in the second message": (
            scope_of("POST", RESPONSES, headers),
            [part(big, more=True), part(big, more=True), part(b"}", more=False)],
        ),
        "a disconnect in the middle of the body": (
            scope_of("POST", RESPONSES, headers),
            [part(answer[:5], more=True), {"type": "http.disconnect"}],
        ),
        "a message without a body": (scope_of("POST", RESPONSES, headers), [{"type": "http.request"}]),
        "a root path": (scope_of("GET", TASK, headers[:1], root_path="/api"), []),
        "under a root path": (scope_of("GET", f"/study{TASK}", headers[:1], root_path="/study"), []),
        "a websocket": (
            {**scope_of("GET", TASK, headers[:1]), "type": "websocket"},
            [{"type": "websocket.connect"}],
        ),
    }


def test_the_loop_reads_a_body_as_the_app_does_message_by_message(snapshot, tmp_path):
    path, token = snapshot
    sent: dict[bool, dict[str, list[Any]]] = {}
    for loop in (True, False):
        with client_on(copy_of(path, tmp_path / f"loop-{loop}.sqlite"), participant_loop=loop) as client:
            task_id = client.get(TASK, headers={"authorization": f"Bearer {token}"}).json()["task"]["id"]
            cases = raw_cases(token, task_id)
            sent[loop] = {
                name: client.portal.call(drive, client.app, scope, messages)  # type: ignore[union-attr]
                for name, (scope, messages) in cases.items()
            }
    for name in sent[True]:
        assert sent[True][name] == sent[False][name], name
    fast = sent[True]
    assert fast["a valid answer in three messages"][0]["status"] == 200
    assert fast["a valid answer in three messages"][1]["body"]["duplicate"] is False
    assert fast["streamed over the limit in the second message"][0]["status"] == 413
    assert fast["a root path"][0]["status"] == 404


def test_a_middleware_the_loop_does_not_apply_stops_the_app_at_start_up(tmp_path):
    from starlette.middleware.gzip import GZipMiddleware

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'db.sqlite'}", background_worker=False)
    app = create_app(settings)
    app.add_middleware(GZipMiddleware)  # the loop's answers would not be compressed
    with pytest.raises(RuntimeError, match="Edge middleware alone"), TestClient(app):
        pass
    plain = create_app(settings, participant_loop=False)
    plain.add_middleware(GZipMiddleware)
    with TestClient(plain) as client:
        assert client.get("/api/v1/health").status_code == 200


# ------------------------------------------------------------------ the parser's promise
def _json_values() -> Any:
    from hypothesis import strategies as st

    leaves = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6)
    return st.recursive(leaves, lambda inner: st.lists(inner, max_size=2) | st.dictionaries(st.text(max_size=4), inner, max_size=2), max_leaves=4)  # fmt: skip


def _bodies() -> Any:
    """JSON texts close to an answer: each field well-typed or anything, now and then an
    extra key, a non-finite number, a lone surrogate, raw bytes; then encoded and cut."""
    from hypothesis import strategies as st

    anything = _json_values()

    def mostly(valid: Any, odd: Any = None) -> Any:
        """``valid`` 8 times in 10, else ``odd`` or any JSON value."""
        other = anything if odd is None else odd
        return st.integers(0, 9).flatmap(lambda k: valid if k < 8 else other if k == 8 else anything)

    required = {
        "response_id": mostly(st.from_regex(r"[A-Za-z0-9_-]{8,64}", fullmatch=True), st.text(max_size=66)),
        "task_id": mostly(st.text(min_size=1, max_size=64), st.text(max_size=66)),
        # near misses a lax parser would take: 1.0, "1", true
        "goal": mostly(
            st.integers(0, 1000),
            st.one_of(
                st.integers(0, 3).map(float),
                st.integers(0, 3).map(str),
                st.booleans(),
                st.integers(-2, 1002),
                st.floats(-2, 1002),
            ),
        ),
    }
    optional = {
        "confidence": mostly(st.integers(1, 7), st.integers(0, 8)),
        "response_time_ms": mostly(st.floats(0, 86_400_000), st.floats() | st.integers(-1, 10**20)),
        "client_shown_at": mostly(st.text(max_size=40), st.text(max_size=41)),
        "focus_lost": mostly(st.booleans(), st.sampled_from([0, 1, "true", "false"])),
        "extra": anything,
    }
    answer = st.fixed_dictionaries(required, optional=optional)
    objects = st.integers(0, 9).flatmap(lambda k: answer if k else anything)
    texts = st.builds(lambda value, ascii: json.dumps(value, ensure_ascii=ascii), objects, st.booleans())
    encoded = texts.map(lambda text: text.encode("utf-8", "surrogatepass"))
    cut = st.builds(
        lambda raw, at, junk: raw[:at] + junk + raw[at:], encoded, st.integers(0, 200), st.binary(max_size=2)
    )
    return st.integers(0, 3).flatmap(lambda k: encoded if k else cut)


def test_what_the_loop_parses_fastapi_parses_to_the_same_values():
    """The loop answers a body itself only when pydantic's JSON parser accepts it
    (``loop._parse``); FastAPI reads it with ``json.loads`` and validates the result. Every
    body the first accepts, the second must accept with the same values, bit for bit."""
    from hypothesis import HealthCheck, given, settings
    from pydantic import ValidationError

    from server.participants.loop import _parse
    from server.participants.schemas import ResponseRequest

    def fastapi_reads(raw: bytes) -> ResponseRequest | None:
        try:
            return ResponseRequest.model_validate(json.loads(raw))
        except (ValueError, ValidationError):  # JSONDecodeError, UnicodeDecodeError
            return None

    accepted = []

    @settings(max_examples=1000, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
    @given(raw=_bodies())
    def check(raw: bytes) -> None:
        ours = _parse(raw)
        if ours is not None:
            theirs = fastapi_reads(raw)
            assert theirs is not None, raw
            assert repr(ours.model_dump()) == repr(theirs.model_dump()), raw
            accepted.append(raw)

    check()
    assert len(accepted) > 250, len(accepted)  # the bodies reached answers the loop takes
