"""PostgreSQL ingests with the store's statistics refresh on and off, alternated in one process.

    eval "$(bash .ci/postgres.sh start)"
    python bench/bench_pg_statistics.py DIR --n 20000 --repeat 4

Each round drops and makes the schema again, ingests the first ``--n`` tree files of DIR
(files, not trees) into the empty PostgreSQL store with ``Store._refresh_statistics`` on
(its thresholds as shipped) or off (a threshold no ingest reaches), and prints the wall time,
this process's CPU and the server's CPU (from ``/proc``). The order alternates round by
round; the word vectors are loaded first, untimed. Autovacuum still runs: where it analyzes
early, "off" shows what the refresh costs; where it does not, what it saves.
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

from bench_pg_ingest import pg_server_pid, server_cpu  # noqa: E402
from machine_speed import loop_seconds  # noqa: E402


def main() -> None:
    import sqlalchemy as sa

    import taskkb.store.facade as facade
    from taskkb.kb import KnowledgeBase

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", type=Path, help="a directory of tree files")
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=4)
    parser.add_argument("--pg", default=os.environ.get("TASKKB_TEST_PG_URL"))
    args = parser.parse_args()
    if not args.pg:
        sys.exit("no PostgreSQL: give --pg or start one with .ci/postgres.sh")
    files = sorted(str(p) for p in args.trees.rglob("*.xml"))[: args.n]
    print(f"machine_speed loop before: {loop_seconds():.2f} s; {len(files)} files")
    shipped = facade.ANALYZE_MIN_ROWS
    postmaster = pg_server_pid(args.pg)
    work = Path(tempfile.mkdtemp(prefix="bench_pg_stats_"))
    runs: dict[str, list[tuple[float, float, float]]] = {"on": [], "off": []}
    try:
        with KnowledgeBase(str(work / "warm.sqlite"), index_dir=work / "index-warm") as kb:
            kb.ingest(files[:1])
        for rep in range(args.repeat):
            for mode in ("on", "off") if rep % 2 == 0 else ("off", "on"):
                facade.ANALYZE_MIN_ROWS = shipped if mode == "on" else sys.maxsize
                engine = sa.create_engine(args.pg)
                with engine.begin() as conn:
                    conn.execute(sa.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
                engine.dispose()
                index = work / f"index-{rep}-{mode}"
                with KnowledgeBase(args.pg, index_dir=index) as kb:
                    srv0, cpu0 = server_cpu(postmaster), time.process_time()
                    started = time.perf_counter()
                    kb.ingest(files)
                    took = (time.perf_counter() - started, time.process_time() - cpu0,
                            server_cpu(postmaster) - srv0)
                runs[mode].append(took)
                print(f"round {rep + 1} {mode:>3}: {took[0]:.2f} s wall, CPU s main {took[1]:.2f}"
                      f" + server {took[2]:.2f}", flush=True)
                shutil.rmtree(index, ignore_errors=True)
    finally:
        facade.ANALYZE_MIN_ROWS = shipped
        shutil.rmtree(work, ignore_errors=True)
    for mode, got in runs.items():
        print(f"{mode:>3}: median wall {statistics.median(g[0] for g in got):.2f} s, server CPU "
              + " / ".join(f"{g[2]:.2f}" for g in got))
    print(f"machine_speed loop after: {loop_seconds():.2f} s")


if __name__ == "__main__":
    main()
