"""Instructions per answer pair, counted by valgrind: a CPU measure these VMs do not blur.

    python benchmarks/instructions.py [--against DIR] [--pairs 4 12] [--clients 32]

units.py's loop (throughput.py's study; each participant does GET task + POST response, all
at once, through the ASGI app on a migrated SQLite file, with the real group commit) runs under
``valgrind --tool=callgrind`` twice per checkout, with ``--pairs``' two counts of pairs a
participant. The difference of the two runs' instructions, over the difference of their pairs,
is what one pair costs: the start-up, the imports and the migrations are the same in both and
drop out. Printed per checkout, and with ``--against DIR`` (another worktree, e.g.
``git worktree add /tmp/before <commit>``, its code imported from there) their ratio.

What is counted: user-space instructions of the one process, the driving client's included
(the same for both checkouts); the kernel's side of a system call is not. Two runs of the same
code agree to ~0.2 %, where the CPU time of the same loop moves by 10-30 % between rounds here
(units.py, throughput.py): a change of a few percent shows here first, and the served
throughput.py decides. Needs valgrind (Debian's ``valgrind``); the runs take ~3 minutes, two at
a time.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_REFS = re.compile(r"I\s+refs:\s+([\d,]+)")


def instructions(root: Path, *, pairs: int, clients: int) -> int:
    """The instructions of one run of the loop of the code at ``root``: set-up and ``pairs`` pairs."""
    command = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
               str(ROOT / "benchmarks" / "units.py"), "--root", str(root), "--clients", str(clients),
               "--pairs-only", str(pairs)]  # fmt: skip
    done = subprocess.run(command, cwd=root, capture_output=True, text=True)
    found = _REFS.search(done.stderr)
    if done.returncode != 0 or found is None:
        raise RuntimeError(f"valgrind run failed ({done.returncode}): {done.stderr[-2000:]}")
    return int(found.group(1).replace(",", ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", type=Path, help="another checkout, measured beside this one")
    parser.add_argument("--pairs", type=int, nargs=2, default=[4, 12], help="the two runs' pairs a participant")
    parser.add_argument("--clients", type=int, default=32)
    args = parser.parse_args()
    few, many = sorted(args.pairs)
    if few == many:
        parser.error("--pairs: two different counts")
    roots = {"this": ROOT} if args.against is None else {"this": ROOT, "against": args.against.resolve()}
    runs = [(name, pairs) for name in roots for pairs in (few, many)]
    with ThreadPoolExecutor(2) as pool:  # valgrind runs one thread at a time: one run a core
        counted = dict(zip(runs, pool.map(lambda run: instructions(roots[run[0]], pairs=run[1],
                                                                  clients=args.clients), runs), strict=True))  # fmt: skip
    per_pair = {}
    print(f"{args.clients} participants, runs of {few} and {many} answer pairs each")
    for name, root in roots.items():
        per_pair[name] = (counted[(name, many)] - counted[(name, few)]) / ((many - few) * args.clients)
        print(f"{name} ({root}): {per_pair[name]:,.0f} instructions per answer pair "
              f"(runs: {counted[(name, few)]:,} and {counted[(name, many)]:,})")  # fmt: skip
    if args.against is not None:
        print(f"this / against, instructions per pair: {per_pair['this'] / per_pair['against']:.3f}")


if __name__ == "__main__":
    main()
