"""``legibility trajectories``: researchers' own motion (JSON or CSV files of x, y and optionally
t) read into a judgement study's config, checked as the server checks a config
(``server.studies.trajectories``, the function behind the dashboard's upload too)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from server.errors import CliError


def cmd_trajectories(args: argparse.Namespace) -> None:
    from server.studies.trajectories import TrajectoryImportError, with_trajectories

    config = _read_config(args.config)
    files = []
    for name in args.files:
        try:
            files.append((name, Path(name).read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError) as exc:
            raise CliError(f"{name}: {exc}") from None
    try:
        updated, checked = with_trajectories(config, files, append=args.append)
    except TrajectoryImportError as exc:
        raise CliError(_message(exc)) from None
    text = json.dumps(updated, indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        print(f"{len(checked.trajectories)} trajectories in {args.out}")
    else:
        print(text, end="")


def _read_config(name: str) -> dict[str, Any]:
    try:
        config = json.loads(Path(name).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CliError(f"--config: {exc}") from None
    if not isinstance(config, dict):
        raise CliError("--config: expected a JSON object (a judgement study's config)")
    return config


def _message(exc: Any) -> str:
    """The first refusal, by its field (as the server's 422 names it)."""
    if not exc.errors:
        return str(exc)
    first = exc.errors[0]
    message = str(first.get("msg", "invalid")).removeprefix("Value error, ")
    place = ".".join(str(p) for p in first.get("loc", ()) if p not in ("judgement", "learning"))
    return message if not place or message.startswith(place) else f"{place}: {message}"


def register(sub: Any) -> None:
    p = sub.add_parser(
        "trajectories", help="read trajectories (JSON or CSV: x, y[, t]) into a judgement study's config"
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="JSON or CSV files (a .csv is read as CSV)")
    p.add_argument("--config", required=True, help="the judgement study's config (JSON) to put them in")
    p.add_argument("--append", action="store_true", help="keep the config's own trajectories, then these")
    p.add_argument("--out", help="write the config here (default: print it)")
    p.set_defaults(func=cmd_trajectories)
