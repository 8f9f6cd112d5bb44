#!/usr/bin/env bash
# `make upgrade-check`: the newest releases pyproject.toml allows, in a scratch venv, with lint
# and the tests run there. Prints every package that moved against requirements-test.txt and
# which check broke; exits non-zero when one did. The locks and .venv are not touched.
# UV is the uv binary to use; the Makefile runs this with pip's index settings in the environment.
set -uo pipefail
cd "$(dirname "$0")/.."
UV=${UV:-uv}
SCRATCH=$(mktemp -d -t legibility-upgrade-XXXXXX)
trap 'rm -rf "$SCRATCH"' EXIT
VENV=$SCRATCH/venv
LOCK=$SCRATCH/newest.txt

$UV pip compile --quiet --universal --fork-strategy fewest --python-version 3.11 --upgrade \
  pyproject.toml requirements/build.in --extra postgres --extra test --extra docs -o "$LOCK" || exit 2
echo "== packages that moved (locked -> newest allowed)"
python3 - requirements-test.txt "$LOCK" <<'PY'
import re, sys
def pins(path):
    found = {}
    for line in open(path):
        m = re.match(r"^([A-Za-z0-9_.\-\[\]]+)==([^\s;]+)", line)
        if m:
            found.setdefault(m.group(1).lower(), m.group(2))
    return found
locked, newest = pins(sys.argv[1]), pins(sys.argv[2])
moved = [(n, locked.get(n, "-"), v) for n, v in sorted(newest.items()) if locked.get(n) != v]
for name, old, new in moved:
    print(f"  {name}: {old} -> {new}")
print(f"  ({len(moved)} of {len(newest)} packages)")
PY

$UV venv --quiet --python python3 "$VENV" || exit 2
$UV pip sync --quiet --python "$VENV/bin/python" "$LOCK" || exit 2
$UV pip install --quiet --python "$VENV/bin/python" --no-deps --no-build-isolation -e . || exit 2

broken=()
run() {  # run NAME COMMAND...: one check, its verdict on one line
  local name=$1; shift
  echo "== $name: $*"
  if "$@"; then echo "== $name: ok"; else echo "== $name: BROKEN"; broken+=("$name"); fi
}
run ruff "$VENV/bin/ruff" check .
run import-contracts "$VENV/bin/lint-imports" --no-cache
run mypy "$VENV/bin/mypy"
run pytest "$VENV/bin/python" -m pytest -q -n 2 --dist loadfile -p no:cacheprovider

if [ ${#broken[@]} -eq 0 ]; then
  echo "upgrade-check: the newest allowed releases pass lint and the tests"
else
  echo "upgrade-check: BROKEN with the newest allowed releases: ${broken[*]}"
  exit 1
fi
