"""Print the environment that makes uv read packages where pip on this machine does.

uv does not read pip's configuration (pip.conf, PIP_* variables). The Makefile prefixes its uv
commands with what this prints, so `make install` resolves from the same index, extra indexes,
find-links directories and certificate bundle as `pip install` would, and names no host itself.
It prints nothing when pip has none of these set (uv's defaults are then pip's defaults).

Usage: `env $(python3 scripts/uv_env.py) uv pip ...`
"""

from __future__ import annotations

import shlex
import subprocess
import sys

#: pip's option -> uv's variable (uv: UV_INDEX and UV_FIND_LINKS take lists)
VARIABLES = {
    "index-url": "UV_DEFAULT_INDEX",
    "extra-index-url": "UV_INDEX",
    "find-links": "UV_FIND_LINKS",
    "cert": "SSL_CERT_FILE",
}
#: pip's configuration in the order pip applies it: a later section overrides an earlier one
SECTIONS = ("global", "install", ":env:")


def pip_configuration() -> dict[str, str]:
    """pip's effective values of the options above, as `pip config list` reports them."""
    listed = subprocess.run(
        [sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True, check=False
    ).stdout
    found: dict[tuple[str, str], str] = {}
    for line in listed.splitlines():
        name, _, value = line.partition("=")
        section, _, option = name.rpartition(".")
        found[section, option] = value.strip().strip("'\"")
    return {
        option: found[section, option]
        for section in SECTIONS
        for option in VARIABLES
        if (section, option) in found
    }


def main() -> None:
    values = pip_configuration()
    assignments = {VARIABLES[option]: value for option, value in values.items()}
    if "UV_FIND_LINKS" in assignments:  # pip separates them by spaces, uv by commas
        assignments["UV_FIND_LINKS"] = ",".join(assignments["UV_FIND_LINKS"].split())
    if "UV_INDEX" in assignments:
        # pip takes the best version from every index; uv's default stops at the first index that
        # has the package at all, which would miss a pinned release a partial mirror lacks
        assignments["UV_INDEX_STRATEGY"] = "unsafe-best-match"
    print(" ".join(f"{name}={shlex.quote(value)}" for name, value in assignments.items()))


if __name__ == "__main__":
    main()
