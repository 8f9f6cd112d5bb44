"""Issue 12, rule 6, kept: functions short enough to read at once, keyword-only parameters
past the first two. An AST walk over the four packages; the exceptions are named below, each
with its reason, and a listed function may not grow."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("legibility", "server", "analysis", "cli")
#: Generated schema migrations are a list of statements, not logic to read.
SKIPPED = ("server/migrations/",)
MAX_LINES = 60

#: Functions allowed over MAX_LINES, with the most lines each may have (none left).
LONG: dict[str, int] = {}

#: Positional parameters past two that a protocol or a convention fixes.
POSITIONAL_BY_PROTOCOL = {
    "server/app.py::__call__",  # ASGI: (scope, receive, send)
    "server/logs.py::__call__",  # ASGI: (scope, receive, send)
    "server/app.py::_too_large",  # an ASGI answer: (limit, scope, send)
    "server/errors.py::__init__",  # ApiError(status, error, message), as an HTTP status line reads
    "cli/bots.py::_call",  # (client, method, path), as httpx's request
    "legibility/randomness.py::step_bits",  # a counter-based hash of (key, episode, step)
}
#: The packages whose every function follows the keyword rule (legibility/ and analysis/ still
#: have formula-like signatures, e.g. boltzmann_table(env, rationality, lapse): their wave).
KEYWORD_RULE = ("server", "cli")
POSITIONAL_LEFT: set[str] = set()


def _functions() -> list[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef]]:
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = path.relative_to(ROOT).as_posix()
            if name.startswith(SKIPPED):
                continue
            for node in ast.walk(ast.parse(path.read_text(), filename=name)):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    found.append((f"{name}::{node.name}", node))
    return found


def _positional(node: ast.FunctionDef | ast.AsyncFunctionDef) -> list[str]:
    names = [a.arg for a in (*node.args.posonlyargs, *node.args.args)]
    return [n for n in names if n not in ("self", "cls")]


def test_functions_are_short_enough_to_read_at_once():
    functions = _functions()
    assert len(functions) > 300  # the walk found the packages
    too_long = [
        f"{name}: {node.end_lineno - node.lineno + 1} lines (line {node.lineno})"
        for name, node in functions
        if node.end_lineno is not None and node.end_lineno - node.lineno + 1 > LONG.get(name, MAX_LINES)
    ]
    assert not too_long, "split these by meaning (rule 6 of issue 12):\n" + "\n".join(too_long)


def test_parameters_past_the_first_two_are_keyword_only():
    allowed = POSITIONAL_BY_PROTOCOL | POSITIONAL_LEFT
    offenders = [
        f"{name} ({', '.join(_positional(node))})"
        for name, node in _functions()
        if name.startswith(KEYWORD_RULE) and len(_positional(node)) > 2 and name not in allowed
    ]
    assert not offenders, "put a * after the second parameter:\n" + "\n".join(offenders)


def test_the_exceptions_are_real():
    """An exception that no longer applies is struck off, so the lists only shrink."""
    functions = dict(_functions())
    lines = {name: (node.end_lineno or node.lineno) - node.lineno + 1 for name, node in functions.items()}
    stale = [name for name in LONG if lines.get(name, 0) <= MAX_LINES]
    stale += [
        name for name in POSITIONAL_BY_PROTOCOL | POSITIONAL_LEFT
        if name not in functions or len(_positional(functions[name])) <= 2
    ]  # fmt: skip
    assert not stale, "no longer needed: " + ", ".join(stale)
