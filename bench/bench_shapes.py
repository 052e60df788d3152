"""`taskkb ingest` against the naive peer (bench/naive_peer.py), on two corpus shapes.

Usage::

    python bench/bench_shapes.py [--n 20000] [--repeat 2] [--shapes A,B] [--per-file-b 100]
                                 [--workdir /work/perf11] [--naive-xml file|tree]

Shape A is one tree per file, shape B ``--per-file-b`` (100) trees per file, both written by
``bench/generate_trees.py`` (its ``--trees-per-file``; the same seed, so the same N trees).
For each shape, ``--repeat`` times, alternating which goes first: ``taskkb --db X ingest DIR``
and ``python bench/naive_peer.py Y DIR``, each a whole process on a fresh database, timed
from start to exit (process start, imports and model load included). Reported per shape:
trees/s of each (N / wall seconds; every run, then the mean), taskkb/naive, CPU seconds
(user + system, the process and its workers), database bytes (the file with its ``-wal``,
``-shm`` and ``-journal``; taskkb's FAISS index directory apart) over the input XML bytes,
and the peak RSS of the largest process (``wait4``'s ``ru_maxrss``: taskkb's forked workers
are not added to the main process). The row counts are checked after every run. The input
files are read once before timing (page cache warm). ``bench/machine_speed.py`` runs before
and after.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from benchutil import ROOT, code_state

PY = sys.executable
TASKKB = str(Path(PY).with_name("taskkb"))


def generate(workdir: Path, n: int, per_file: int) -> Path:
    """The corpus of ``n`` trees, ``per_file`` per file (reused when already complete)."""
    out = workdir / f"trees-n{n}-k{per_file}"
    done = workdir / f"{out.name}.done"
    if done.exists() and out.is_dir():
        return out
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    subprocess.run([PY, str(ROOT / "bench/generate_trees.py"), str(out), "--n", str(n),
                    "--trees-per-file", str(per_file)], check=True, stdout=subprocess.DEVNULL)
    done.write_text("ok\n")
    print(f"generated {out} in {time.perf_counter() - t0:.0f} s")
    return out


def corpus_bytes(d: Path) -> tuple[int, int]:
    """(files, bytes) of the .xml files under ``d``; reads each once (warms the page cache)."""
    files = total = 0
    for p in d.rglob("*.xml"):
        total += len(p.read_bytes())
        files += 1
    return files, total


def remove_db(db: Path) -> None:
    for suffix in ("", "-wal", "-shm", "-journal"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    index = Path(f"{db}.index")
    if index.is_dir():
        shutil.rmtree(index)


def db_bytes(db: Path) -> tuple[int, int]:
    """(database with -wal/-shm/-journal, index directory) bytes."""
    main = sum(os.path.getsize(f"{db}{s}") for s in ("", "-wal", "-shm", "-journal")
               if os.path.exists(f"{db}{s}"))
    index = Path(f"{db}.index")
    extra = sum(p.stat().st_size for p in index.rglob("*") if p.is_file()) if index.is_dir() else 0
    return main, extra


def run(cmd: list[str], log: Path) -> dict[str, float]:
    """Run one whole process; its wall seconds, CPU seconds and peak RSS (MB)."""
    with log.open("w") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "rss": ru.ru_maxrss / 1024}


def count_rows(db: Path, table: str) -> int:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        return conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0]


def machine_speed() -> str:
    out = subprocess.run([PY, str(ROOT / "bench/machine_speed.py")], capture_output=True,
                         text=True, check=True).stdout.strip()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--shapes", default="A,B", help="A (1 tree per file), B (--per-file-b)")
    ap.add_argument("--per-file-b", type=int, default=100)
    ap.add_argument("--workdir", type=Path, default=Path("/work/perf11"))
    ap.add_argument("--naive-xml", choices=("file", "tree"), default="file",
                    help="naive_peer.py --xml: the text kept per tree (taskkb keeps the file's)")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    shapes = {"A": 1, "B": args.per_file_b}
    wanted = [s.strip() for s in args.shapes.split(",") if s.strip()]

    print(f"# taskkb ingest against the naive peer, N = {args.n:,}\n")
    print(f"{code_state()}; load average {os.getloadavg()[0]:.2f}; {os.cpu_count()} CPUs")
    print(f"machine speed before: {machine_speed()}\n")
    rows = []
    for shape in wanted:
        per_file = shapes[shape]
        corpus = generate(args.workdir, args.n, per_file)
        files, in_bytes = corpus_bytes(corpus)
        res: dict[str, list[dict[str, float]]] = {"taskkb": [], "naive": []}
        for rep in range(args.repeat):
            order = ("taskkb", "naive") if rep % 2 == 0 else ("naive", "taskkb")
            for tool in order:
                db = args.workdir / f"{tool}-{shape}.sqlite"
                remove_db(db)
                if tool == "taskkb":
                    cmd = [TASKKB, "--db", str(db), "ingest", str(corpus)]
                else:
                    cmd = [PY, str(ROOT / "bench/naive_peer.py"), "--xml", args.naive_xml,
                           str(db), str(corpus)]
                r = run(cmd, args.workdir / f"{tool}-{shape}-{rep}.log")
                stored = count_rows(db, "tasks" if tool == "taskkb" else "trees")
                if stored != args.n:
                    raise SystemExit(f"{tool} stored {stored} trees, not {args.n}")
                r["db"], r["index"] = db_bytes(db)
                res[tool].append(r)
                print(f"shape {shape} run {rep + 1} {tool:6}: {r['wall']:7.1f} s, "
                      f"{args.n / r['wall']:7.0f} trees/s, cpu {r['cpu']:6.1f} s, "
                      f"rss {r['rss']:5.0f} MB, db {r['db'] / 1e6:8.1f} MB"
                      + (f" + index {r['index'] / 1e6:.1f} MB" if r["index"] else ""),
                      flush=True)
                remove_db(db)
        rows.append((shape, per_file, files, in_bytes, res))

    print(f"\nmachine speed after: {machine_speed()}; load average {os.getloadavg()[0]:.2f}\n")
    print("| shape | files | input XML | tool | trees/s (runs) | mean trees/s | taskkb / naive "
          "| CPU s | db bytes / XML bytes | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for shape, per_file, files, in_bytes, res in rows:
        means = {t: sum(args.n / r["wall"] for r in rs) / len(rs) for t, rs in res.items()}
        for tool in ("taskkb", "naive"):
            rs = res[tool]
            runs = " / ".join(f"{args.n / r['wall']:,.0f}" for r in rs)
            ratio = f"**{means['taskkb'] / means['naive']:.2f}**" if tool == "taskkb" else ""
            cpu = " / ".join(f"{r['cpu']:.1f}" for r in rs)
            dbr = max(r["db"] for r in rs) / in_bytes
            idx = max(r["index"] for r in rs) / in_bytes
            dbs = f"{dbr:.2f}" + (f" (+{idx:.2f} index)" if idx else "")
            rss = max(r["rss"] for r in rs)
            print(f"| {shape} ({per_file}/file) | {files:,} | {in_bytes / 1e6:.1f} MB | {tool} "
                  f"| {runs} | {means[tool]:,.0f} | {ratio} | {cpu} | {dbs} | {rss:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
