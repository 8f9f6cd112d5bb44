"""Trajectories researchers bring: JSON or CSV files of points x, y (and optionally times t),
read into the paths a judgement study shows (checked afterwards by the study's workspace,
``Workspace.read_path``, like any path of a config).

JSON: a list of points (``[[x, y], ...]``, ``[[x, y, t], ...]`` or ``[{"x": .., "y": .., "t": ..}, ...]``),
an object ``{"label": .., "path": [...]}``, or ``{"trajectories": [such objects]}``.
CSV: a header naming the columns ``x`` and ``y`` (and optionally ``t``, and ``trajectory``, whose
values split one file into several trajectories, labelled by them), then one point per row.
A trajectory without a label is labelled by its file's name.
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

#: Columns a CSV file may have; ``x`` and ``y`` it must.
CSV_COLUMNS = ("trajectory", "x", "y", "t")


class TrajectoryFileError(ValueError):
    """A file that does not hold trajectories: the message names the file and where in it."""


def read_trajectories(text: str, *, name: str) -> list[dict[str, Any]]:
    """The trajectories of one file, ``[{"label": .., "path": [[x, y(, t)], ...]}, ...]``; a
    ``.csv`` name is read as CSV, any other as JSON."""
    if name.lower().endswith(".csv"):
        return _from_csv(text, name=name)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TrajectoryFileError(f"{name}: not JSON ({exc.msg} at line {exc.lineno})") from None
    items = data["trajectories"] if isinstance(data, dict) and "trajectories" in data else [data]
    if not isinstance(items, list) or not items:
        raise TrajectoryFileError(f"{name}: trajectories: expected a non-empty list")
    out = []
    for i, item in enumerate(items):
        where = f"{name}: trajectories[{i}]" if len(items) > 1 else name
        label, points = (item.get("label"), item.get("path")) if isinstance(item, dict) else (None, item)
        if label is not None and not isinstance(label, str):
            raise TrajectoryFileError(f"{where}: label: expected a string")
        out.append({"label": label or _stem(name, i, len(items)), "path": _points(points, where=where)})
    return out


def _stem(name: str, index: int, count: int) -> str:
    stem = name.rsplit("/", 1)[-1].rsplit(".", 1)[0] or "trajectory"
    return stem if count == 1 else f"{stem} {index}"


def _points(raw: Any, *, where: str) -> list[list[int | float]]:
    if not isinstance(raw, list) or not raw:
        raise TrajectoryFileError(f"{where}: path: expected a non-empty list of points")
    points = []
    for i, point in enumerate(raw):
        if isinstance(point, dict):
            unknown = sorted(set(point) - {"x", "y", "t"})
            if unknown or not {"x", "y"} <= set(point):
                raise TrajectoryFileError(f"{where}: path[{i}]: expected an object with x, y and optionally t")
            point = [point["x"], point["y"]] + ([point["t"]] if "t" in point else [])
        if not isinstance(point, list) or len(point) not in (2, 3):
            raise TrajectoryFileError(f"{where}: path[{i}]: expected [x, y] or [x, y, t], got {point!r}")
        points.append([_number(v, where=f"{where}: path[{i}]") for v in point])
    return points


def _number(value: Any, *, where: str) -> int | float:
    """A coordinate or time; a whole number stays an integer (a grid's cells are integers)."""
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise TrajectoryFileError(f"{where}: expected a number, got {value!r}")
    if isinstance(value, int) or (isinstance(value, str) and value.lstrip("+-").isdigit()):
        return int(value)
    try:
        number = float(value)
    except ValueError:
        raise TrajectoryFileError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise TrajectoryFileError(f"{where}: expected a finite number, got {value!r}")
    return number


def _from_csv(text: str, *, name: str) -> list[dict[str, Any]]:
    reader = csv.reader(io.StringIO(text.lstrip("\ufeff")))
    header = [h.strip().lower() for h in next(reader, [])]
    unknown = sorted(set(header) - set(CSV_COLUMNS))
    if unknown or "x" not in header or "y" not in header or len(set(header)) != len(header):
        raise TrajectoryFileError(
            f"{name}: row 1: the header names the columns x, y and optionally t and trajectory, got {header!r}"
        )
    paths: dict[str, list[list[int | float]]] = {}
    for row_number, row in enumerate(reader, start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank lines (a trailing newline) carry nothing
        if len(row) != len(header):
            raise TrajectoryFileError(f"{name}: row {row_number}: expected {len(header)} values, got {len(row)}")
        values = dict(zip(header, (cell.strip() for cell in row), strict=True))
        where = f"{name}: row {row_number}"
        point = [_number(values[c], where=f"{where}: {c}") for c in ("x", "y", "t") if c in values]
        paths.setdefault(values.get("trajectory", ""), []).append(point)
    if not paths:
        raise TrajectoryFileError(f"{name}: no points after the header")
    return [{"label": key or _stem(name, i, len(paths)), "path": path} for i, (key, path) in enumerate(paths.items())]
