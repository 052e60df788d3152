"""PostgreSQL against SQLite ingest of the same files, in one run, alternated.

    eval "$(bash .ci/postgres.sh start)"          # a throwaway server (no fsync)
    python bench/bench_pg_ingest.py DIR --n 5000 --repeat 3

Each round ingests the first ``--n`` tree files of DIR into a new SQLite file and into an
empty PostgreSQL schema, and prints trees/s of each, their medians and the ratio to SQLite.
``bench/machine_speed.py``'s loop is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from machine_speed import loop_seconds  # noqa: E402

KINDS = ("sqlite", "postgresql")


def main() -> None:
    import sqlalchemy as sa

    from taskkb.kb import KnowledgeBase

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", type=Path, help="a directory of tree files")
    parser.add_argument("--n", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--pg", default=os.environ.get("TASKKB_TEST_PG_URL"),
                        help="PostgreSQL URL (default: $TASKKB_TEST_PG_URL)")
    args = parser.parse_args()
    if not args.pg:
        sys.exit("no PostgreSQL: give --pg or start one with .ci/postgres.sh")
    files = sorted(str(p) for p in args.trees.rglob("*.xml"))[: args.n]
    print(f"machine_speed loop before: {loop_seconds():.2f} s; {len(files)} files")
    rates: dict[str, list[float]] = {k: [] for k in KINDS}
    work = Path(tempfile.mkdtemp(prefix="bench_pg_"))
    try:
        for rep in range(args.repeat):
            for kind in KINDS:
                if kind == "sqlite":
                    url = str(work / f"kb{rep}.sqlite")
                else:
                    engine = sa.create_engine(args.pg)
                    with engine.begin() as conn:
                        conn.execute(sa.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
                    engine.dispose()
                    url = args.pg
                with KnowledgeBase(url, index_dir=work / f"index-{rep}-{len(kind)}") as kb:
                    started = time.perf_counter()
                    report = kb.ingest(files)
                    seconds = time.perf_counter() - started
                rates[kind].append(report.stored / seconds)
                print(f"{kind:<22} round {rep + 1}: {report.stored} trees, "
                      f"{report.stored / seconds:,.0f} trees/s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    median = {k: statistics.median(v) for k, v in rates.items()}
    print("\n| store | median trees/s | ratio to SQLite |\n|---|---|---|")
    for kind in KINDS:
        print(f"| {kind} | {median[kind]:,.0f} | {median[kind] / median['sqlite']:.2f} |")
    print(f"\nmachine_speed loop after: {loop_seconds():.2f} s")


if __name__ == "__main__":
    main()
