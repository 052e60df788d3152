"""PostgreSQL against SQLite ingest of the same files, in one run, alternated.

    eval "$(bash .ci/postgres.sh start)"          # a throwaway server (no fsync)
    python bench/bench_pg_ingest.py DIR --n 5000 --repeat 3

Each round ingests the first ``--n`` tree files of DIR (files, not trees: with 100 trees per
file, ``--n 50`` is 5,000 trees) into a new SQLite file and into an empty PostgreSQL schema,
and prints trees/s of each, their medians and the ratio to SQLite (of the medians, and
round by round); the order alternates round by round, and one file is ingested untimed
first (the word vectors are loaded once).
``bench/machine_speed.py``'s loop is printed before and after.

Sizes, against issue 11's target ``1.5 * (input XML bytes + 200 * trees)``: PostgreSQL's is
``pg_database_size`` after the ingest minus its value for the empty knowledge base just
before it (the schema dropped and made again, the tables created by opening the knowledge
base: the same way), and the largest tables (``pg_total_relation_size``: heap, TOAST and
indexes) of the last round; SQLite's is the file with its ``-wal``. The FAISS index directory
is outside both databases and is not counted.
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


def pg_size(url: str) -> int:
    """``pg_database_size`` of the database of ``url``, in bytes."""
    import sqlalchemy as sa

    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(
                sa.text("SELECT pg_database_size(current_database())")).scalar_one())
    finally:
        engine.dispose()


def pg_tables(url: str) -> list[tuple[str, int]]:
    """The tables of schema public and their ``pg_total_relation_size``, largest first."""
    import sqlalchemy as sa

    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text(
                "SELECT c.relname, pg_total_relation_size(c.oid) FROM pg_class c "
                "JOIN pg_namespace n ON n.oid = c.relnamespace "
                "WHERE n.nspname = 'public' AND c.relkind = 'r' ORDER BY 2 DESC")).all()
    finally:
        engine.dispose()
    return [(str(name), int(size)) for name, size in rows]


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
    in_bytes = sum(os.path.getsize(f) for f in files)
    print(f"machine_speed loop before: {loop_seconds():.2f} s; {len(files)} files, "
          f"{in_bytes:,} bytes of XML; load average {os.getloadavg()[0]:.2f}")
    rates: dict[str, list[float]] = {k: [] for k in KINDS}
    sizes: dict[str, list[int]] = {k: [] for k in KINDS}
    stored = 0
    tables: list[tuple[str, int]] = []
    work = Path(tempfile.mkdtemp(prefix="bench_pg_"))
    try:
        # Load the word vectors once, untimed (else the first round's store pays for it).
        with KnowledgeBase(str(work / "warm.sqlite"), index_dir=work / "index-warm") as kb:
            kb.ingest(files[:1])
        for rep in range(args.repeat):
            for kind in KINDS if rep % 2 == 0 else KINDS[::-1]:
                if kind == "sqlite":
                    url = str(work / f"kb{rep}.sqlite")
                else:
                    engine = sa.create_engine(args.pg)
                    with engine.begin() as conn:
                        conn.execute(sa.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
                    engine.dispose()
                    url = args.pg
                with KnowledgeBase(url, index_dir=work / f"index-{rep}-{len(kind)}") as kb:
                    empty = pg_size(args.pg) if kind == "postgresql" else 0
                    started = time.perf_counter()
                    report = kb.ingest(files)
                    seconds = time.perf_counter() - started
                if kind == "postgresql":
                    size = pg_size(args.pg) - empty
                    tables = pg_tables(args.pg)
                else:
                    size = sum(os.path.getsize(f"{url}{s}") for s in ("", "-wal")
                               if os.path.exists(f"{url}{s}"))
                stored = report.stored
                rates[kind].append(report.stored / seconds)
                sizes[kind].append(size)
                print(f"{kind:<22} round {rep + 1}: {report.stored} trees, "
                      f"{report.stored / seconds:,.0f} trees/s, {size:,} bytes", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    median = {k: statistics.median(v) for k, v in rates.items()}
    target = 1.5 * (in_bytes + 200 * stored)
    print(f"\n{stored:,} trees, {in_bytes:,} bytes of XML: target 1.5 × (XML + 200 bytes per "
          f"tree) = {target:,.0f} bytes\n")
    print("| store | median trees/s | ratio to SQLite | db bytes (largest round) | db / target |"
          "\n|---|---|---|---|---|")
    for kind in KINDS:
        print(f"| {kind} | {median[kind]:,.0f} | **{median[kind] / median['sqlite']:.2f}** "
              f"| {max(sizes[kind]):,} | {max(sizes[kind]) / target:.2f} |")
    paired = [pg / lite for pg, lite in zip(rates["postgresql"], rates["sqlite"], strict=True)]
    print("\nPostgreSQL / SQLite round by round: " + " / ".join(f"{r:.2f}" for r in paired)
          + f" (median {statistics.median(paired):.2f})")
    print("\nPostgreSQL's largest relations, last round (heap + TOAST + indexes):")
    for name, size in tables[:8]:
        print(f"  {name:<28} {size:>14,} bytes")
    print(f"\nmachine_speed loop after: {loop_seconds():.2f} s")


if __name__ == "__main__":
    main()
