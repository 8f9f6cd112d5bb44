"""The server's commands: ``serve``, ``bots``, ``export``, ``backup``, ``restore`` (the method, docs/method.md).

Each command imports what it needs inside its function: `legibility --help` and the
core commands start without loading uvicorn, SQLAlchemy or pandas.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
from pathlib import Path
from typing import Any

from server import DEFAULT_DATABASE_URL
from server.errors import CliError
from server.settings import Settings, trusted_proxies


def _database_url(args: argparse.Namespace) -> str:
    # Settings() rather than the cached get_settings(): `serve` rewrites the environment
    # below for the app, which uvicorn may build in this very process.
    return str(args.db or Settings().database_url)


def _admin_token(url: str) -> tuple[str, str]:
    """The configured admin token, or one generated once and kept beside the SQLite file;
    and what to print about it: the token itself only when it was just generated (a log
    keeps what a start prints), otherwise where it is read from."""
    token = Settings().admin_token
    if token:
        return token, "from $LEGIBILITY_ADMIN_TOKEN"
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    folder = (
        Path(parsed.database).parent
        if parsed.get_backend_name() == "sqlite" and parsed.database
        else Path("data")
    )
    path = folder / "admin_token"
    folder.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    try:
        # readable by its owner alone from the first byte on (no window before a chmod)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return path.read_text().strip(), f"in {path}"
    with os.fdopen(fd, "w") as file:
        file.write(token + "\n")
    return token, f"{token}  (generated; kept in {path})"


def _check_port_free(host: str, port: int) -> None:
    """Refuse a port another server listens on before printing anything (uvicorn would
    only fail after the links and the token were shown)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise CliError(f"--host: cannot use {host!r}: {exc.strerror or exc}") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        # as uvicorn does: a port left in TIME_WAIT is free, one with a listener is not
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            raise CliError(
                f"--port: {host}:{port} is already in use ({exc.strerror}); choose another port, "
                f"e.g. `make run PORT={port + 1}` or `legibility serve --port {port + 1}`"
            ) from None


def _serve_settings(args: argparse.Namespace, *, url: str) -> tuple[Settings, str]:
    """The environment's settings with the flags of `serve` in them (a public URL the
    operator set, LEGIBILITY_PUBLIC_URL, wins over the address served on), and what to
    print about the admin token."""
    from pydantic import ValidationError

    try:
        base = Settings()
        if args.trusted_proxies is not None:
            base = base.model_copy(update={"trusted_proxies": ",".join(trusted_proxies(args.trusted_proxies))})
    except (ValidationError, ValueError) as exc:
        raise CliError(f"--trusted-proxies or $LEGIBILITY_TRUSTED_PROXIES: {_first_error(exc)}") from None
    public = base.public_url if "public_url" in base.model_fields_set else f"http://{args.host}:{args.port}"
    token, shown = _admin_token(url)
    return base.model_copy(update={"database_url": url, "admin_token": token, "public_url": public}), shown


def _first_error(exc: Exception) -> str:
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        return str(exc.errors()[0]["msg"]).removeprefix("Value error, ")
    return str(exc)


#: prometheus-client's multiprocess mode: where each worker process writes its metrics.
METRICS_DIR = "PROMETHEUS_MULTIPROC_DIR"


def _metrics_directory() -> tuple[Path, bool]:
    """A fresh directory for the workers' metric files, and whether it is this start's own
    (removed at exit). An operator's PROMETHEUS_MULTIPROC_DIR is kept but emptied: values a
    previous server left would be summed into this one's."""
    import tempfile

    configured = os.environ.get(METRICS_DIR)
    if not configured:
        return Path(tempfile.mkdtemp(prefix="legibility-metrics-")), True
    folder = Path(configured)
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.db"):
        stale.unlink()
    return folder, False


class _Terminated(Exception):
    """SIGTERM reached `legibility serve` (from a supervisor, ``docker stop``, ``kill``)."""


def _terminated(_signum: int, _frame: object) -> None:
    raise _Terminated


def cmd_serve(args: argparse.Namespace) -> None:
    # before anything imports prometheus_client, which reads it once (server.metrics)
    metrics, own = _metrics_directory()
    os.environ[METRICS_DIR] = str(metrics)
    # uvicorn shuts down on SIGTERM and then raises it again, whose default action ends the
    # process before any ``finally`` runs: here it unwinds instead, and is raised once the
    # metrics folder is removed, so that the process still ends by the signal (as a
    # supervisor expects of a stop it asked for).
    previous = signal.signal(signal.SIGTERM, _terminated)
    terminated = False
    try:
        _serve(args)
    except _Terminated:
        terminated = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        if own:
            import shutil

            shutil.rmtree(metrics, ignore_errors=True)
    if terminated:
        signal.raise_signal(signal.SIGTERM)


def _serve(args: argparse.Namespace) -> None:
    import uvicorn
    from uvicorn.config import LOG_LEVELS

    from server.db import Database, hide_password, shown_url
    from server.logs import log_config
    from server.migrate import upgrade

    _check_port_free(args.host, args.port)
    url = _database_url(args)
    try:
        upgrade(url)
    except Exception as exc:  # a wrong URL or an unreachable server: say so in one line
        message = f"{exc.__class__.__name__}: {hide_password(str(exc), url)}".splitlines()[0]
        raise CliError(f"--db: cannot migrate {shown_url(url)}: {message}") from None
    settings, token = _serve_settings(args, url=url)
    public = settings.public_url
    # The app reads its Settings from the environment (in each uvicorn worker process too).
    os.environ.update(settings.to_environment())
    if args.demo:
        from server.studies.demo import ensure_demo_studies

        db = Database(url)
        slugs = ensure_demo_studies(db)
        db.dispose()
        print("Demo studies:", flush=True)
        for slug in slugs:
            print(f"  participant link: {public}/s/{slug}?PROLIFIC_PID=demo-participant", flush=True)
    print(f"Database:    {shown_url(url)}", flush=True)
    print(f"Admin token: {token}", flush=True)
    print(f"Dashboard:   {public}/admin    API docs: {public}/docs", flush=True)
    proxies = settings.trusted_proxies
    uvicorn.run(
        "server.app:create_served_app",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=args.log_level,
        log_config=log_config(LOG_LEVELS[args.log_level], args.log_format),
        access_log=False,  # uvicorn's would log query strings; the app's RequestLog logs each request
        # X-Forwarded-For/-Proto from the configured proxies alone; uvicorn's own default would
        # believe any process on 127.0.0.1, and with no proxy configured nobody is believed.
        proxy_headers=bool(proxies),
        forwarded_allow_ips=proxies,
        # Participants think for seconds between requests: keep their connections open.
        timeout_keep_alive=75,
    )


def _token_file() -> str | None:
    """The admin token `legibility serve` keeps in data/admin_token (the default SQLite's folder), if any."""
    path = Path("data") / "admin_token"
    return path.read_text().strip() if path.is_file() else None


def cmd_bots(args: argparse.Namespace) -> None:
    from cli.bots import BotConfig, run_bots, summary

    config = BotConfig(
        url=args.url.rstrip("/"), study=args.study, participants=args.participants, model=args.model,
        rationality=args.rationality, lapse=args.lapse, rt_median_ms=args.rt_median_ms, rt_sigma=args.rt_sigma,
        time_scale=args.time_scale, seed=args.seed, patience=args.patience, sigma=args.sigma,
        pilot=not args.not_pilot, admin_token=args.admin_token or Settings().admin_token or _token_file(),
    )  # fmt: skip
    if config.pilot and not config.admin_token:
        sys.exit(
            "legibility bots: bots are pilot participants, which needs the admin token "
            "(--admin-token, $LEGIBILITY_ADMIN_TOKEN or data/admin_token); --not-pilot makes them ordinary ones"
        )
    result = summary(run_bots(config))
    if args.record:
        Path(args.record).write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "bots"}, indent=2))
    else:
        print(
            f"{result['participants']} bots: {result['statuses']}, {result['answered']} answers, {result['errors']} errors"
        )
    for reason, count in result["refusals"].items():
        print(f"legibility bots: {count} refused: {reason}", file=sys.stderr)
    if result["statuses"].get("unreachable"):
        print(f"legibility bots: unreachable: {result['unreachable']}", file=sys.stderr)  # the first bot's, once
        sys.exit(1)


def cmd_export(args: argparse.Namespace) -> None:
    from sqlalchemy.exc import OperationalError, ProgrammingError

    from server.db import Database, MissingDatabase, hide_password, require_database, shown_url
    from server.errors import ApiError
    from server.export.codebook import codebook_table
    from server.export.service import export_tables, payments_table, study_header, to_csv
    from server.studies.service import get_study

    url = _database_url(args)
    try:
        require_database(url)  # a mistyped SQLite path: one line, and no file created
    except MissingDatabase as exc:
        raise CliError(f"--db: {exc}") from None
    db = Database(url)
    try:
        with db.transaction() as session:
            tables = export_tables(session, slug=args.study, include_pilot=args.include_pilot)
            header = study_header(get_study(session, args.study))
            if args.payments:
                tables["payments"] = payments_table(
                    session, slug=args.study, include_pilot=args.include_pilot
                )
    except ApiError as exc:
        raise CliError(f"--study: {exc.message}") from None
    except (OperationalError, ProgrammingError) as exc:
        raise CliError(
            f"--db: {shown_url(url)} is not a study database ({hide_password(str(exc.orig), url)})"
        ) from None
    finally:
        db.dispose()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tables["codebook"] = codebook_table(payments=args.payments)  # what every column means
    (out / "study.json").write_text(json.dumps(header, indent=2))  # as the zip's: slug, kind, config
    written = [str(out / "study.json")]
    for name, frame in tables.items():
        path = out / f"{name}.{args.format}"
        if args.format == "csv":
            path.write_text(to_csv(frame))  # spreadsheet formulas neutralised
        elif args.format == "parquet":
            frame.to_parquet(path, index=False)
        else:
            path.write_text(frame.to_json(orient="records", indent=2))
        written.append(str(path))
    print(json.dumps({"study": args.study, "files": written}, indent=2))


def cmd_analyze(args: argparse.Namespace) -> None:
    from analysis.report import MissingDatabase, analyze, study_slugs

    if args.export:
        _analyze_exports(args)
        return
    url = _database_url(args)
    try:
        known = study_slugs(url)
    except MissingDatabase as exc:
        raise CliError(f"--db: {exc}") from None
    missing = [s for s in args.study or [] if s not in known]
    if missing:
        from server.db import shown_url

        raise CliError(f"--study: no study {missing[0]!r} in {shown_url(url)}")
    # progress bars only on a terminal: stdout is the JSON below, and a piped stderr stays clean
    analyze(url, args.out, args.study or None, include_excluded=args.include_excluded, progress=sys.stderr.isatty())
    print(json.dumps({"report": str(Path(args.out) / "report.md"), "studies": args.study or known}, indent=2))


def _analyze_exports(args: argparse.Namespace) -> None:
    """``analyze --export``: the studies of exports (zips or folders) instead of a database."""
    from analysis.data import ExportError
    from analysis.report import analyze_exports

    if args.db or args.study:
        raise CliError(f"--export: reads its studies from the exports; leave out {'--db' if args.db else '--study'}")
    try:
        numbers = analyze_exports([Path(p) for p in args.export], args.out, include_excluded=args.include_excluded,
                                  progress=sys.stderr.isatty())  # fmt: skip
    except ExportError as exc:
        raise CliError(f"--export: {exc}") from None
    print(json.dumps({"report": str(Path(args.out) / "report.md"), "studies": list(numbers)}, indent=2))


def cmd_backup(args: argparse.Namespace) -> None:
    from server.backup import BackupError, backup

    try:
        summary = backup(url=_database_url(args), out=Path(args.out))
    except BackupError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(summary))


def cmd_restore(args: argparse.Namespace) -> None:
    from server.backup import BackupError, restore

    try:
        summary = restore(url=_database_url(args), source=Path(args.source), force=args.force)
    except BackupError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(summary))


def register_server_commands(sub: Any) -> None:
    from cli.trajectories import register as register_trajectories

    _register_serve(sub)
    _register_study_commands(sub)
    register_trajectories(sub)
    _register_backup_commands(sub)


def _register_serve(sub: Any) -> None:
    p = sub.add_parser("serve", help="migrate the database to head and serve the study server")
    p.add_argument(
        "--db", help=f"SQLAlchemy URL (default: $LEGIBILITY_DATABASE_URL or {DEFAULT_DATABASE_URL})"
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    p.add_argument("--demo", action="store_true", help="create the demo studies if missing")
    p.add_argument(
        "--log-level", default="warning", choices=["critical", "error", "warning", "info", "debug", "trace"],
        help="info and below: also one line per request",
    )  # fmt: skip
    p.add_argument("--log-format", default="text", choices=["text", "json"], help="json: one JSON object a line")
    p.add_argument(
        "--trusted-proxies", metavar="IPS",
        help="comma-separated IPs/CIDRs of the reverse proxies whose X-Forwarded-For/-Proto are believed "
        "(default: $LEGIBILITY_TRUSTED_PROXIES, else none)",
    )  # fmt: skip
    p.set_defaults(func=cmd_serve)


def _register_study_commands(sub: Any) -> None:
    """bots, export and analyze: a running study's participants, its data and its report."""
    p = sub.add_parser("bots", help="simulated participants against a running server, over HTTP")
    p.add_argument("--url", required=True)
    p.add_argument("--study", required=True)
    p.add_argument("--participants", type=int, default=10)
    p.add_argument(
        "--model", choices=["Q-OBS-P", "Q-OBS-D", "nearest"], default="Q-OBS-P",
        help="the observer the bots follow; nearest: the goal nearest as the crow flies (no model's)",
    )  # fmt: skip
    p.add_argument("--sigma", type=float, default=0.3, help="Q-OBS-D's sigma")
    p.add_argument("--rationality", type=float, default=1.0)
    p.add_argument("--lapse", type=float, default=0.05)
    p.add_argument("--rt-median-ms", type=float, default=1500.0)
    p.add_argument("--rt-sigma", type=float, default=0.5)
    p.add_argument("--time-scale", type=float, default=0.0, help="real seconds per reported second")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--patience", type=float, default=120.0,
        help="seconds to retry an unreachable server, or to wait out a rate limit's Retry-After",
    )  # fmt: skip
    p.add_argument("--record", help="write every bot's acknowledged response ids here (JSON)")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--not-pilot", action="store_true",
        help="join as ordinary participants (by default bots are pilots: left out of exports and payments)",
    )  # fmt: skip
    p.add_argument(
        "--admin-token",
        help="the server's admin token, to ask for the preview link pilot bots join with "
        "(default: $LEGIBILITY_ADMIN_TOKEN, else data/admin_token)",
    )
    p.set_defaults(func=cmd_bots)

    p = sub.add_parser("export", help="write a study's tidy tables")
    p.add_argument("--db", help="SQLAlchemy URL")
    p.add_argument("--study", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--format", choices=["csv", "parquet", "json"], default="csv")
    p.add_argument("--include-pilot", action="store_true")
    p.add_argument("--payments", action="store_true", help="also write payments (platform ids)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("analyze", help="human vs model observers: a Markdown report with figures")
    p.add_argument("--db", help="SQLAlchemy URL")
    p.add_argument("--out", required=True)
    p.add_argument("--study", nargs="+", help="study slugs (default: all)")
    p.add_argument(
        "--export", nargs="+", metavar="PATH",
        help="analyse studies from their exports (the dashboard's zip, or a folder `legibility export` wrote) "
        "instead of a database",
    )  # fmt: skip
    p.add_argument(
        "--include-excluded", action="store_true",
        help="also analyse the answers of participants the attention checks excluded",
    )  # fmt: skip
    p.set_defaults(func=cmd_analyze)


def _register_backup_commands(sub: Any) -> None:
    p = sub.add_parser("backup", help="a consistent copy of the database while the server serves")
    p.add_argument("--db", help="SQLAlchemy URL")
    p.add_argument("--out", required=True, metavar="FILE", help="the backup file (written whole, or not at all)")
    p.set_defaults(func=cmd_backup)

    p = sub.add_parser("restore", help="a backup into an empty database, then migrated to head")
    p.add_argument("--db", help="SQLAlchemy URL")
    p.add_argument("--from", dest="source", required=True, metavar="FILE", help="a file `legibility backup` wrote")
    p.add_argument("--force", action="store_true", help="replace what the database holds")
    p.set_defaults(func=cmd_restore)
