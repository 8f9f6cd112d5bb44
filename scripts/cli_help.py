"""Rewrite docs/cli.md's help blocks from the real `legibility --help` and `legibility <command>
--help` (80 columns, as argparse wraps them in a terminal of that width): the first code block
of the page and of each `## <command>` section. A command without a section gets one, after
the section of the command listed before it, with a line to write about it.

    .venv/bin/python scripts/cli_help.py        # then review `git diff docs/cli.md`
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "cli.md"
BLOCK = re.compile(r"```\n.*?```\n", re.S)


def help_text(*command: str) -> str:
    env = {**os.environ, "COLUMNS": "80"}
    done = subprocess.run([sys.executable, "-m", "cli.main", *command, "--help"], cwd=ROOT, env=env,
                          capture_output=True, text=True, check=True)  # fmt: skip
    return done.stdout


def commands() -> list[str]:
    """The subcommands `legibility --help` lists, in its order."""
    found = re.search(r"\{([a-z,-]+)\}", help_text())
    assert found, "no {command,...} in legibility --help"
    return found.group(1).split(",")


def main() -> None:
    head, *sections = re.split(r"(?m)^(?=## )", PAGE.read_text())
    by_name = {section.split("\n", 1)[0][3:].strip(): section for section in sections}
    head = BLOCK.sub(lambda _: f"```\n{help_text()}```\n", head, count=1)
    order = [name for name in by_name]
    for previous, name in zip([None, *commands()], commands(), strict=False):
        if name not in by_name:
            by_name[name] = f"## {name}\n\nTODO: what `{name}` does.\n\n```\n```\n\n"
            order.insert(order.index(previous) + 1 if previous in order else 0, name)
        by_name[name] = BLOCK.sub(lambda _, n=name: f"```\n{help_text(n)}```\n", by_name[name], count=1)
    PAGE.write_text(head + "".join(by_name[name] for name in order))


if __name__ == "__main__":
    main()
