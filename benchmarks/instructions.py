"""Instructions per answer pair, counted by valgrind: a CPU measure these VMs do not blur.

    python benchmarks/instructions.py [--against DIR] [--pairs 10] [--clients 32]

units.py's loop (throughput.py's study; each participant does GET task + POST response, all
at once, through the ASGI app on a migrated SQLite file, with the real group commit) runs under
``valgrind --tool=callgrind``, which counts the instructions of the thread that runs the event
loop during ``--pairs`` pairs a participant, after a warm-up of 8 (a callgrind client request,
from a three-line C file compiled here, switches the counting on and off). Printed per
checkout, and with ``--against DIR`` (another worktree, e.g. ``git worktree add /tmp/before
<commit>``, its code imported from there) their ratio; the two run at once, one a core.

What is counted: user-space instructions of that thread, the driving client's included (the
same for both checkouts); the kernel's side of a system call is not. Two runs of the same code
agree to ~0.2 % (hash seed fixed), where the CPU time of the same loop moves by 10-30 % between
rounds here (units.py, throughput.py): a change of a few percent shows here first, and the served
throughput.py decides. Needs valgrind and its header (Debian's ``valgrind``) and a C compiler.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from units import COUNTING_WARM_UP_PAIRS, checkouts  # this folder's: the script runs from benchmarks/

ROOT = Path(__file__).resolve().parents[1]
_COLLECTED = re.compile(r"Collected\s*:\s*(\d+)")
_TOGGLE = """#include <valgrind/callgrind.h>
void legibility_toggle_collect(void) { CALLGRIND_TOGGLE_COLLECT; }
"""


def collector(folder: Path) -> Path:
    """The shared library whose one function switches callgrind's counting on or off."""
    source, library = folder / "toggle.c", folder / "toggle.so"
    source.write_text(_TOGGLE)
    compiler = shutil.which("cc") or shutil.which("gcc")
    done = None if compiler is None else subprocess.run(
        [compiler, "-shared", "-fPIC", "-O1", "-o", str(library), str(source)], capture_output=True, text=True)  # fmt: skip
    if done is None or done.returncode != 0 or shutil.which("valgrind") is None:
        sys.exit("instructions.py needs valgrind, its header valgrind/callgrind.h and a C compiler "
                 "(Debian: apt-get install valgrind gcc)" + (f": {done.stderr.strip()}" if done else ""))  # fmt: skip
    return library


def instructions(root: Path, *, library: Path, pairs: int, clients: int) -> int:
    """The instructions of ``pairs`` pairs a participant of the code at ``root``."""
    command = ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--callgrind-out-file=/dev/null",
               sys.executable, str(ROOT / "benchmarks" / "units.py"), "--root", str(root), "--clients", str(clients),
               "--pairs", str(pairs), "--collect", str(library)]  # fmt: skip
    done = subprocess.run(command, cwd=root, capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    found = _COLLECTED.search(done.stderr)
    if done.returncode != 0 or found is None:
        raise RuntimeError(f"valgrind run failed ({done.returncode}): {done.stderr[-2000:]}")
    return int(found.group(1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", type=Path, help="another checkout, measured beside this one")
    parser.add_argument("--pairs", type=int, default=10, help="answer pairs a participant, counted")
    parser.add_argument("--clients", type=int, default=32)
    args = parser.parse_args()
    roots = checkouts(args.against)
    with tempfile.TemporaryDirectory() as folder, ThreadPoolExecutor(2) as pool:
        library = collector(Path(folder))
        counts = pool.map(lambda root: instructions(root, library=library, pairs=args.pairs, clients=args.clients),
                          roots.values())  # fmt: skip
        per_pair = {name: count / (args.pairs * args.clients) for name, count in zip(roots, counts, strict=True)}
    print(f"{args.clients} participants x {args.pairs} answer pairs, after a warm-up of {COUNTING_WARM_UP_PAIRS}")
    for name, root in roots.items():
        print(f"{name} ({root}): {per_pair[name]:,.0f} instructions per answer pair")
    if args.against is not None:
        print(f"this / against, instructions per pair: {per_pair['this'] / per_pair['against']:.3f}")


if __name__ == "__main__":
    main()
