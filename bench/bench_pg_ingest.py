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

CPU seconds of each round, since the wall clock of a shared machine counts time spent waiting
for a core: this process (``time.process_time``), its worker processes (``RUSAGE_CHILDREN``,
counted when they end, with the ingest) and, for PostgreSQL, the server's processes (from
``/proc``, when the server runs on this machine and its ``postmaster.pid`` can be read).

``--write-paths``: instead, only the store's write of the same trees (read once from a SQLite
ingest, untimed), through each way of bulk inserting on PostgreSQL, alternated round by
round: ``copy`` (binary ``COPY`` through psycopg 3: what the store does), ``executemany``
(SQLAlchemy's executemany: psycopg 3's pipelined ``executemany``, the store before it) and
``values`` (multi-row ``INSERT ... VALUES``, about 30,000 parameters a statement); SQLite's
own path beside them for scale. Batches of 1,000 trees, each one transaction (tasks, their
sources and file keys, and one vector per tree), as an ingest writes them.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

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


def pg_server_pid(url: str) -> int | None:
    """The postmaster's pid, when the server is local and its data directory readable."""
    import sqlalchemy as sa

    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            data = conn.execute(sa.text("SHOW data_directory")).scalar_one()
        return int(Path(data, "postmaster.pid").read_text().split()[0])
    except (sa.exc.SQLAlchemyError, OSError, ValueError, IndexError):
        return None
    finally:
        engine.dispose()


def server_cpu(postmaster: int | None) -> float:
    """User + system CPU seconds of the postmaster and its children (the backends), now."""
    if postmaster is None:
        return 0.0
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            fields = Path("/proc", entry, "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(entry) == postmaster or int(fields[1]) == postmaster:
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def children_cpu() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def _values_rows(conn: Any, table: Any, rows: Sequence[Mapping[str, Any]]) -> bool:
    """Multi-row ``INSERT ... VALUES``, at most about 30,000 parameters a statement."""
    import sqlalchemy as sa

    per = max(1, 30000 // len(rows[0]))
    for start in range(0, len(rows), per):
        conn.execute(sa.insert(table).values(list(rows[start : start + per])))
    return True


def write_paths(files: list[str], args: argparse.Namespace, in_bytes: int) -> None:
    """Time the store's bulk write alone, path by path (see the module's docstring)."""
    import numpy as np
    import sqlalchemy as sa

    import taskkb.store.sql as store_sql
    from taskkb.kb import KnowledgeBase
    from taskkb.store import TaskRecord, open_store

    paths: dict[str, Any] = {"copy": store_sql._copy_rows,
                             "executemany": lambda *_: False, "values": _values_rows}
    work = Path(tempfile.mkdtemp(prefix="bench_pg_paths_"))
    try:
        with KnowledgeBase(str(work / "src.sqlite"), index_dir=work / "index") as kb:
            kb.ingest(files)
            ids = kb.store.task_ids()
            tasks = kb.store.get_tasks(ids)
            model = next(m for m in kb.store.models() if m.dim > 0)
            vid, vectors = kb.store.get_embeddings("word", model.id, ids)
        assert list(vid) == ids
        records = [TaskRecord(t.tree_id, t.source, t.canonical_json, t.content_hash,
                              t.source_xml, t.category, tuple(t.tags), dict(t.meta))
                   for t in tasks]
        print(f"{len(records):,} trees, {len(set(r.source_xml for r in records)):,} texts, "
              f"word vectors of dim {vectors.shape[1]}")
        postmaster = pg_server_pid(args.pg)
        kinds = ["sqlite", *paths]
        results: dict[str, list[tuple[float, float, float]]] = {k: [] for k in kinds}
        for rep in range(args.repeat):
            for kind in kinds if rep % 2 == 0 else kinds[::-1]:
                if kind == "sqlite":
                    url = f"sqlite:///{work / f'w{rep}.sqlite'}"
                else:
                    engine = sa.create_engine(args.pg)
                    with engine.begin() as conn:
                        conn.execute(sa.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
                    engine.dispose()
                    url = args.pg
                    store_sql._copy_rows = paths[kind]
                store = open_store(url)
                try:
                    wall0, cpu0 = time.perf_counter(), time.process_time()
                    srv0 = server_cpu(postmaster if kind != "sqlite" else None)
                    for start in range(0, len(records), 1000):
                        with store.transaction() as tx:
                            m = tx.get_or_create_model(model)
                            out = tx.add_tasks(records[start : start + 1000])
                            tx.put_vectors("word", m.id, [o.task_id for o in out],
                                           np.asarray(vectors[start : start + 1000]))
                    took = (time.perf_counter() - wall0, time.process_time() - cpu0,
                            server_cpu(postmaster if kind != "sqlite" else None) - srv0)
                finally:
                    store.close()
                    store_sql._copy_rows = paths["copy"]
                results[kind].append(took)
                print(f"{kind:<12} round {rep + 1}: {took[0]:.2f} s wall, CPU s "
                      f"{took[1]:.2f} here + {took[2]:.2f} server", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\n{len(records):,} trees ({in_bytes:,} bytes of XML), medians of "
          f"{args.repeat} rounds:\n")
    print("| path | wall s | CPU s here | CPU s server | CPU s total | trees/s (wall) |\n"
          "|---|---|---|---|---|---|")
    for kind, runs in results.items():
        wall, here, srv = (statistics.median(r[i] for r in runs) for i in range(3))
        print(f"| {kind} | {wall:.2f} | {here:.2f} | {srv:.2f} | {here + srv:.2f} "
              f"| {len(records) / wall:,.0f} |")


def main() -> None:
    import sqlalchemy as sa

    from taskkb.kb import KnowledgeBase

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", type=Path, help="a directory of tree files")
    parser.add_argument("--n", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--write-paths", action="store_true",
                        help="time only the store's write, path by path (see above)")
    parser.add_argument("--pg", default=os.environ.get("TASKKB_TEST_PG_URL"),
                        help="PostgreSQL URL (default: $TASKKB_TEST_PG_URL)")
    parser.add_argument("--pg-jobs", type=int, default=None,
                        help="worker processes of the PostgreSQL ingests (default: the "
                             "default, as SQLite's)")
    args = parser.parse_args()
    if not args.pg:
        sys.exit("no PostgreSQL: give --pg or start one with .ci/postgres.sh")
    files = sorted(str(p) for p in args.trees.rglob("*.xml"))[: args.n]
    in_bytes = sum(os.path.getsize(f) for f in files)
    print(f"machine_speed loop before: {loop_seconds():.2f} s; {len(files)} files, "
          f"{in_bytes:,} bytes of XML; load average {os.getloadavg()[0]:.2f}")
    if args.write_paths:
        write_paths(files, args, in_bytes)
        print(f"\nmachine_speed loop after: {loop_seconds():.2f} s")
        return
    rates: dict[str, list[float]] = {k: [] for k in KINDS}
    cpus: dict[str, list[tuple[float, float, float]]] = {k: [] for k in KINDS}
    postmaster = pg_server_pid(args.pg)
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
                    cpu0, kids0, srv0 = time.process_time(), children_cpu(), server_cpu(
                        postmaster if kind == "postgresql" else None)
                    report = kb.ingest(files, jobs=args.pg_jobs
                                       if kind == "postgresql" else None)
                    seconds = time.perf_counter() - started
                    cpu = (time.process_time() - cpu0, children_cpu() - kids0,
                           server_cpu(postmaster if kind == "postgresql" else None) - srv0)
                if kind == "postgresql":
                    size = pg_size(args.pg) - empty
                    tables = pg_tables(args.pg)
                else:
                    size = sum(os.path.getsize(f"{url}{s}") for s in ("", "-wal")
                               if os.path.exists(f"{url}{s}"))
                stored = report.stored
                rates[kind].append(report.stored / seconds)
                sizes[kind].append(size)
                cpus[kind].append(cpu)
                print(f"{kind:<22} round {rep + 1}: {report.stored} trees, "
                      f"{report.stored / seconds:,.0f} trees/s, {seconds:.2f} s wall, CPU s "
                      f"main {cpu[0]:.2f} + workers {cpu[1]:.2f} + server {cpu[2]:.2f}, "
                      f"{size:,} bytes", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    median = {k: statistics.median(v) for k, v in rates.items()}
    target = 1.5 * (in_bytes + 200 * stored)
    print(f"\n{stored:,} trees, {in_bytes:,} bytes of XML: target 1.5 × (XML + 200 bytes per "
          f"tree) = {target:,.0f} bytes\n")
    print("| store | median trees/s | ratio to SQLite | CPU s: main + workers + server "
          "(medians) | db bytes (largest round) | db / target |\n|---|---|---|---|---|---|")
    for kind in KINDS:
        m = [statistics.median(c[i] for c in cpus[kind]) for i in range(3)]
        print(f"| {kind} | {median[kind]:,.0f} | **{median[kind] / median['sqlite']:.2f}** "
              f"| {m[0]:.2f} + {m[1]:.2f} + {m[2]:.2f} = {sum(m):.2f} "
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
