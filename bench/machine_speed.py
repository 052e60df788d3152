"""How fast this machine is right now: a fixed pure-Python loop, timed.

Usage::

    python bench/machine_speed.py [--runs 3]

Prints the seconds each run of 20 million additions took (the loop of docs/performance.md).
On the project's 2-core machine it ranged from 1.37 to 2.40 s during one afternoon with
nothing else of ours running, and ingest rates moved with it. Run it before and after a
benchmark and quote it beside the result.
"""

from __future__ import annotations

import argparse
import time

ADDITIONS = 20_000_000
# Module-level code, as the loop was first run (names are globals: slower than in a
# function, and the numbers of docs/performance.md are for this form).
_LOOP = compile(f"total = 0\nfor i in range({ADDITIONS}):\n    total += i\n", "<loop>", "exec")


def loop_seconds() -> float:
    """Seconds for ``ADDITIONS`` integer additions in a module-level Python ``for`` loop."""
    namespace: dict[str, int] = {}
    start = time.perf_counter()
    exec(_LOOP, namespace)  # our own constant code
    took = time.perf_counter() - start
    assert namespace["total"] == ADDITIONS * (ADDITIONS - 1) // 2
    return took


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    runs = [loop_seconds() for _ in range(args.runs)]
    print("loop seconds: " + " / ".join(f"{r:.2f}" for r in runs) + f" (best {min(runs):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
