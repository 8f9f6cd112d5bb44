"""Issue 12, rules 4 and 5: statuses, kinds and observer names are StrEnums (stored as their
plain values, served to the pages as constants.js), limits are named once, and the
configuration comes only from Settings."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import time
from enum import Enum

import httpx
import pytest
from sqlalchemy import select, text
from sqlalchemy.exc import StatementError

from legibility.observers import ObserverName
from server import enums
from server.constants_js import PATH, javascript
from server.db import Database
from server.enums import RunStatus, SnippetKind, StudyKind, StudyState
from server.limits import CONFIDENCE_MAX, CONFIDENCE_MIN
from server.models import Condition, Run, Study
from server.settings import Settings
from tests.factories import ADMIN_TOKEN, ROOT, Participant, create, learning_config, run_cli
from tests.servers import free_port


def test_constants_js_is_generated_from_the_enums_and_served(app_client):
    assert PATH.read_text() == javascript(), "run `python -m server.constants_js`"
    served = app_client.get("/static/js/constants.js")
    assert served.status_code == 200
    assert 'export const StudyState = Object.freeze({ DRAFT: "draft", ACTIVE: "active", PAUSED: "paused" });' in served.text
    assert 'Q_OBS_L: "Q-OBS-L"' in served.text
    assert f"export const CONFIDENCE_MAX = {CONFIDENCE_MAX};" in served.text
    for page in ("participant.js", "admin.js"):
        assert 'from "./constants.js"' in app_client.get(f"/static/js/{page}").text


def test_the_columns_hold_the_plain_values_and_give_back_members(app_client, database_url):
    create(app_client, learning_config("vocab", conditions=[{"observer": "human", "runs": 1},
                                                             {"observer": "Q-OBS-P", "runs": 1}]))  # fmt: skip
    db = Database(database_url)
    try:
        with db.transaction() as session:
            study = session.scalars(select(Study).where(Study.slug == "vocab")).one()
            assert study.kind is StudyKind.LEARNING and study.status is StudyState.ACTIVE
            observers = session.scalars(select(Condition.observer).order_by(Condition.id)).all()
            assert observers == [ObserverName.HUMAN, ObserverName.Q_OBS_P]
            assert all(isinstance(o, ObserverName) for o in observers)
            statuses = set(session.scalars(select(Run.status)))
            assert statuses == {RunStatus.WAITING, RunStatus.RUNNING}
            # in the database: the very strings the migrations and the export have always had
            raw = session.execute(text("SELECT kind, status FROM studies WHERE slug = 'vocab'")).one()
            assert tuple(raw) == ("learning", "active")
            assert set(session.scalars(text("SELECT observer FROM conditions"))) == {"human", "Q-OBS-P"}
    finally:
        db.dispose()


def test_a_value_outside_its_enum_never_reaches_the_database(app_client, database_url):
    create(app_client, learning_config("vocab-bad"))
    db = Database(database_url)
    try:
        with pytest.raises(StatementError, match="'stalled' is not a valid RunStatus"), db.transaction() as session:
            run = session.scalars(select(Run)).first()
            assert run is not None
            run.status = "stalled"  # type: ignore[assignment]  # the wrong type is the point
            session.flush()
        with db.transaction() as session:  # rolled back: nothing changed
            assert set(session.scalars(text("SELECT status FROM runs"))) <= {"waiting", "running"}
    finally:
        db.dispose()


def test_the_api_names_the_allowed_values_and_refuses_others(app_client):
    spec = app_client.get("/openapi.json").json()["components"]["schemas"]
    assert spec["ObserverName"]["enum"] == [o.value for o in ObserverName]
    assert spec["StudyState"]["enum"] == ["draft", "active", "paused"]
    refused = app_client.post(
        "/api/v1/admin/studies", json=learning_config("vocab-x", conditions=[{"observer": "Q-OBS-X", "runs": 1}]),
        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
    )
    assert refused.status_code == 422
    assert refused.json()["error"] == "invalid_request"
    assert "conditions[0].observer" in refused.json()["message"]
    listed = app_client.get("/api/v1/admin/studies", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
    assert all(s["slug"] != "vocab-x" for s in listed.json())


def test_confidence_outside_the_scale_is_refused_naming_it(app_client):
    create(app_client, learning_config("vocab-conf", ask_confidence=True))
    person = Participant(app_client, "vocab-conf")
    task = person.task()
    for confidence in (CONFIDENCE_MIN - 1, CONFIDENCE_MAX + 1):
        refused = person.answer(task, confidence=confidence)
        assert refused.status_code == 422, refused.text
        assert "confidence" in refused.json()["message"]
    assert person.answer(task, confidence=CONFIDENCE_MAX).status_code == 200
    assert SnippetKind(task["task"]["kind"]) in (SnippetKind.PRACTICE, SnippetKind.LEARNING)


def test_settings_survive_the_trip_through_the_environment(monkeypatch):
    settings = Settings(database_url="sqlite:///x.sqlite", admin_token="t" * 20, worker_interval=0.25,
                        background_worker=False, public_url="https://study.example.org", lock_timeout_ms=999)  # fmt: skip
    for name in list(os.environ):
        if name.startswith("LEGIBILITY_"):
            monkeypatch.delenv(name)
    for name, value in settings.to_environment().items():
        monkeypatch.setenv(name, value)
    assert Settings() == settings


def test_serve_prints_the_operators_public_url_and_hands_its_flags_to_the_app(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LEGIBILITY_")}
    env |= {"LEGIBILITY_PUBLIC_URL": "https://study.example.org", "LEGIBILITY_ADMIN_TOKEN": ADMIN_TOKEN}
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--demo", "--db", db, "--port", str(port), "--workers", "2"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        lines = [proc.stdout.readline() for _ in range(5)] if proc.stdout else []
        assert any("https://study.example.org/s/demo-learning?" in line for line in lines), lines
        assert any(f"Database:    {db}" in line for line in lines), lines
        deadline = time.monotonic() + 60
        while True:  # the workers read the token and the database the flags gave
            try:
                answer = httpx.get(f"http://127.0.0.1:{port}/api/v1/admin/studies", timeout=2,
                                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})  # fmt: skip
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "the server did not come up"
                time.sleep(0.2)
        assert answer.status_code == 200
        assert {s["slug"] for s in answer.json()} >= {"demo-learning", "demo-judgement"}
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=30)


def test_the_command_line_names_the_choices_as_plain_strings():
    wrong = run_cli("simulate", "--shaping", "bogus", check=False, timeout=60)
    assert wrong.returncode == 2
    assert "(choose from 'paper', 'cost', 'potential', 'policy')" in wrong.stderr
    assert "Shaping." not in wrong.stderr
    wrong = run_cli("plan", "--fallback", "Q-OBS-X", check=False, timeout=60)
    assert "(choose from 'Q-L', 'Q-OBS-D', 'Q-OBS-P', 'Q-OBS-L')" in wrong.stderr


# ------------------------------------------------------------ states in SQL text
#: Where SQL text is written: the driver's statements and SQLAlchemy's text().
_SQL_MAKERS = {"Sql", "text", "InsertRows"}
_QUOTED = re.compile(r"'([^']*)'")


def _state_names() -> dict[str, list[str]]:
    """Each value of every enum the server names states with, and the members that hold it."""
    found = [e for e in vars(enums).values() if isinstance(e, type) and issubclass(e, Enum)]
    names: dict[str, list[str]] = {}
    for enum in [*found, ObserverName]:
        for member in enum:
            names.setdefault(str(member.value), []).append(f"{enum.__name__}.{member.name}")
    return names


def _module_fragments(tree: ast.Module) -> dict[str, ast.expr]:
    """The module's top-level ``NAME = ...`` (the fragments statements are built of)."""
    found: dict[str, ast.expr] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            found |= {t.id: node.value for t in targets if isinstance(t, ast.Name)}
    return found


def _children(node: ast.AST) -> list[ast.expr | None]:
    if isinstance(node, ast.JoinedStr | ast.Dict):
        return list(node.values)
    if isinstance(node, ast.BinOp):
        return [node.left, node.right]
    if isinstance(node, ast.Tuple | ast.List):
        return list(node.elts)
    if isinstance(node, ast.FormattedValue):
        return [node.value]
    return []


def _sql_pieces(node: ast.AST, fragments: dict[str, ast.expr], seen: frozenset[str] = frozenset()) -> list[str]:
    """The literal text an SQL expression is written with: constants, the constant parts of
    f-strings, and the module's fragments they name (a call, e.g. sql_literal(...), adds none)."""
    if isinstance(node, ast.Constant):
        return [node.value] if isinstance(node.value, str) else []
    if isinstance(node, ast.Name):
        named = fragments.get(node.id)
        return [] if named is None or node.id in seen else _sql_pieces(named, fragments, seen | {node.id})
    return [piece for child in _children(node) if child is not None for piece in _sql_pieces(child, fragments, seen)]


def _called(node: ast.Call) -> str:
    func = node.func
    return func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""


def _sql_texts() -> list[tuple[str, list[str]]]:
    """Every Sql(...), text(...) and InsertRows(...) in server/: where, and its literal text."""
    found = []
    for path in sorted((ROOT / "server").rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        fragments = _module_fragments(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and _called(node) in _SQL_MAKERS:
                args = [*node.args, *(k.value for k in node.keywords)]
                where = f"{path.relative_to(ROOT).as_posix()}:{node.lineno}"
                found.append((where, [piece for arg in args for piece in _sql_pieces(arg, fragments)]))
    return found


def test_no_sql_text_spells_a_state_its_enum_names():
    """A state in a statement comes from its enum (``sql_literal(AssignmentStatus.LEASED)``, or a
    bound parameter): renaming a state can never silently break a query."""
    states = _state_names()
    texts = _sql_texts()
    assert len(texts) > 40  # the scan found the statements
    spelled = sorted({
        f"{where}: '{literal}' ({' or '.join(states[literal])})"
        for where, pieces in texts
        for piece in pieces
        for literal in _QUOTED.findall(piece)
        if literal in states
    })  # fmt: skip
    assert not spelled, "name these states by their enum (server.driver.sql_literal):\n" + "\n".join(spelled)
