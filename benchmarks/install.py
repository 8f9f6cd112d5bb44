"""How long a newcomer's install takes: `make install` in a fresh clone, warm package cache.

Clones this checkout's HEAD into a temporary folder and times `make install` there (a new
.venv, uv, the whole test lock, the project and its compiled loop), then, side by side in the
same run, the pip install the project used before the lock (`pip install -e '.[test]'` into a
fresh venv), so the ratio holds on a noisy machine. Each is run ``--rounds`` times, alternating;
the first round of each warms the caches and is reported apart.

    .venv/bin/python benchmarks/install.py [--rounds 3] [--no-pip]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fresh_clone(base: Path) -> Path:
    clone = base / "clone"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
    return clone


def time_make_install(base: Path) -> float:
    clone = fresh_clone(base)
    started = time.perf_counter()
    proc = subprocess.run(["make", "--no-print-directory", "install"], cwd=clone, capture_output=True, text=True)
    elapsed = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"make install failed:\n{proc.stdout}\n{proc.stderr}")
    return elapsed


def time_pip_install(base: Path) -> float:
    clone = fresh_clone(base)
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "venv", str(clone / ".venv")], check=True)
    proc = subprocess.run(
        [str(clone / ".venv/bin/python"), "-m", "pip", "install", "--quiet", "-e", ".[test,docs,postgres]"],
        cwd=clone, capture_output=True, text=True,
    )  # fmt: skip
    elapsed = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"pip install failed:\n{proc.stderr}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--no-pip", action="store_true", help="time make install only")
    args = parser.parse_args()
    cases = {"make install (uv, lock)": time_make_install}
    if not args.no_pip:
        cases["pip install -e '.[test,docs,postgres]'"] = time_pip_install
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, case in cases.items():
            with tempfile.TemporaryDirectory() as base:
                times[name].append(case(Path(base)))
                shutil.rmtree(base, ignore_errors=True)
    for name, values in times.items():
        warm = values[1:] or values
        print(f"{name:45s} first {values[0]:6.1f} s   warm median {statistics.median(warm):6.1f} s   "
              f"all {', '.join(f'{v:.1f}' for v in values)}")  # fmt: skip
    if len(times) == 2:
        uv, pip = (statistics.median(v[1:] or v) for v in times.values())
        print(f"ratio make install / pip install (warm medians): {uv / pip:.2f}")


if __name__ == "__main__":
    main()
