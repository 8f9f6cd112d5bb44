"""The project installed as a user installs it: `pip install .` (not editable) into a fresh venv,
then `legibility serve --demo` from another directory serves the pages and migrates.

The project itself is built and installed for real (its wheel, with the compiled loop); only
its third-party dependencies are borrowed from the test environment's site-packages (a path
in a .pth file), so the test takes seconds rather than the minutes a full download takes.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import httpx
import pytest

from tests.factories import ADMIN_TOKEN, ROOT
from tests.servers import free_port

#: What a source checkout has that an installed copy must not need.
NOT_SHIPPED = (
    ".git",
    ".venv",
    "results",
    "data",
    "build",
    "*.egg-info",
    "__pycache__",
    ".*_cache",
    "test-output",
)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the project installed from a copy of the source tree; returns its bin/."""
    base = tmp_path_factory.mktemp("install")
    source = base / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*NOT_SHIPPED), symlinks=True)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=120)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    # dependencies only: the tested environment's own copy of the project is an editable finder
    # hook (a .pth of its own), which a plain path entry does not run
    Path(site, "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    proc = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--no-deps", str(source)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    shutil.rmtree(source)  # nothing may be read from the source tree from now on
    bin_dir: Path = venv / "bin"
    return bin_dir


def test_the_installed_package_is_a_copy_not_the_source_tree(installed: Path, tmp_path: Path) -> None:
    where = subprocess.run(
        [str(installed / "python"), "-c",
         "import cli, server, analysis, legibility, server.migrate as m; "
         "print(cli.__file__, server.__file__, analysis.__file__, legibility.__file__, m.HERE)"],
        cwd=tmp_path, check=True, capture_output=True, text=True,
    ).stdout.split()  # fmt: skip
    venv = installed.parent.resolve()
    for path in where:
        assert Path(path).resolve().is_relative_to(venv), f"{path} is not inside the installed venv"
        assert not Path(path).resolve().is_relative_to(ROOT)
    assert (Path(where[-1]) / "alembic.ini").is_file()
    assert (Path(where[-1]) / "web" / "participant.html").is_file()


def _serve(bin_dir: Path, cwd: Path, port: int) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LEGIBILITY_", "PYTHON"))}
    env["LEGIBILITY_ADMIN_TOKEN"] = ADMIN_TOKEN
    return subprocess.Popen(
        [str(bin_dir / "legibility"), "serve", "--demo", "--port", str(port)],
        cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip


def _wait_up(proc: subprocess.Popen[str], base: str) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"legibility serve exited: {proc.stderr.read() if proc.stderr else ''}")
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            time.sleep(0.2)
    raise AssertionError("legibility serve did not come up")


def test_legibility_serve_demo_from_another_directory_migrates_and_serves_the_pages(
    installed: Path, tmp_path: Path
) -> None:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = _serve(installed, tmp_path, port)
    try:
        _wait_up(proc, base)
        pages = {path: httpx.get(base + path, timeout=10) for path in ("/", "/admin", "/s/demo-learning")}
        for path, page in pages.items():
            assert page.status_code == 200, (path, page.text[:200])
            assert "text/html" in page.headers["content-type"]
        assert "/static/js/participant.js" in pages["/s/demo-learning"].text
        script = httpx.get(f"{base}/static/js/participant.js", timeout=10)
        assert script.status_code == 200 and "import" in script.text
        assert httpx.get(f"{base}/static/css/app.css", timeout=10).status_code == 200
        study = httpx.get(f"{base}/api/v1/studies/demo-judgement", timeout=10)
        assert study.status_code == 200, study.text
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        slugs = {
            s["slug"] for s in httpx.get(f"{base}/api/v1/admin/studies", headers=admin, timeout=10).json()
        }
        assert {"demo-learning", "demo-judgement"} <= slugs
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=30)
    # the default database, relative to where the command ran, is at the newest migration
    database = tmp_path / "data" / "legibility.sqlite"
    with sqlite3.connect(database) as conn:
        (revision,) = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    heads = sorted(p.name for p in (ROOT / "server" / "migrations" / "versions").glob("*.py"))
    assert revision == heads[-1].split("_")[0]
