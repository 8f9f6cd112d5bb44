"""The documentation site: `mkdocs build --strict` succeeds, every page of the nav is built, the
built site loads nothing from another site (it is read offline), the docs name no file that
is not in the repository, and the command-line page has every subcommand and flag."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
#: Names of files outside the repository that the documentation must not point at.
FORBIDDEN = ("DESIGN.md", "../shared")
EXTERNAL = re.compile(r"^\s*(https?:)?//", re.IGNORECASE)
#: url(...) in a stylesheet that fetches from another site (inline SVG data and relative paths are fine)
CSS_EXTERNAL = re.compile(r"""(@import\s+(url\()?\s*['"]?|url\(\s*['"]?)(https?:)?//""", re.IGNORECASE)


def _config() -> dict:
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load((ROOT / "mkdocs.yml").read_text())


def _nav_pages(nav: list) -> list[str]:
    pages: list[str] = []
    for entry in nav:
        value = next(iter(entry.values())) if isinstance(entry, dict) else entry
        if isinstance(value, list):
            pages += _nav_pages(value)
        elif not EXTERNAL.match(value):
            pages.append(value)
    return pages


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("mkdocs")
    missing = [page for page in _nav_pages(_config()["nav"]) if not (DOCS / page).is_file()]
    assert not missing, f"in the nav of mkdocs.yml but not in docs/: {', '.join(missing)}"
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def test_every_page_of_the_nav_is_built(site: Path):
    config = _config()
    pages = _nav_pages(config["nav"])
    assert "method.md" in pages and "index.md" in pages
    directory_urls = config.get("use_directory_urls", True)
    for page in pages:
        stem = page.removesuffix(".md")
        if not directory_urls or stem == "index" or stem.endswith("/index"):
            built = site / f"{stem}.html"
        else:
            built = site / stem / "index.html"
        assert built.is_file(), f"{page}: no {built.relative_to(site)} in the built site"


class _Fetches(HTMLParser):
    """What a page makes the browser fetch: scripts, stylesheets, fonts, icons, images, frames."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag in ("script", "img", "iframe", "source", "audio", "video") and a.get("src"):
            self.urls.append(a["src"] or "")
        if tag == "link" and a.get("href"):  # stylesheet, preload (fonts), preconnect, icon, ...
            rel = (a.get("rel") or "").lower().split()
            if not set(rel) & {"next", "prev", "canonical", "alternate"}:
                self.urls.append(a["href"] or "")


def test_the_built_site_loads_nothing_from_another_site(site: Path):
    pages = sorted(site.rglob("*.html"))
    assert len(pages) > 10
    external = []
    for page in pages:
        parser = _Fetches()
        parser.feed(page.read_text(encoding="utf-8"))
        external += [f"{page.relative_to(site)}: {url}" for url in parser.urls if EXTERNAL.match(url)]
        external += [f"{page.relative_to(site)}: inline style fetches {m.group(0)}"
                     for m in CSS_EXTERNAL.finditer(page.read_text(encoding="utf-8"))]  # fmt: skip
    for sheet in sorted(site.rglob("*.css")):
        external += [f"{sheet.relative_to(site)}: {m.group(0)}" for m in CSS_EXTERNAL.finditer(sheet.read_text())]
    assert not external, "the site must work offline:\n" + "\n".join(external)


def test_the_docs_name_no_file_outside_the_repository():
    files = [ROOT / "README.md", ROOT / "mkdocs.yml", *sorted(p for p in DOCS.rglob("*") if p.is_file())]
    found = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in files
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
        if any(name in line for name in FORBIDDEN)
    ]
    assert not found, "\n".join(found)


def _help(*command: str) -> str:
    done = subprocess.run([sys.executable, "-m", "cli.main", *command, "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env={**os.environ, "COLUMNS": "80"}, check=True)  # fmt: skip
    return done.stdout


def test_the_command_line_page_has_every_subcommand_and_every_flag():
    """docs/cli.md shows each `legibility <command> --help` (scripts/cli_help.py rewrites them):
    a section for every subcommand `legibility --help` lists, naming every flag it takes and
    every set of choices ({text,json})."""
    listed = re.search(r"\{([a-z,-]+)\}", _help())
    assert listed, "legibility --help lists no {command,...}"
    page = (DOCS / "cli.md").read_text()
    sections = {part.split("\n", 1)[0].strip(): part for part in re.split(r"(?m)^## ", page)[1:]}
    missing = []
    for command in listed.group(1).split(","):
        if command not in sections:
            missing.append(f"{command}: no '## {command}' section")
            continue
        text, section = _help(command), sections[command]
        flags = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text)) - {"--help"}
        missing += [f"{command}: {flag}" for flag in sorted(flags) if not re.search(rf"{flag}(?![a-z0-9-])", section)]
        missing += [f"{command}: {choices}" for choices in sorted(set(re.findall(r"\{[^}]+\}", text))) if choices not in section]
    assert not missing, "docs/cli.md lacks (run scripts/cli_help.py):\n" + "\n".join(missing)
