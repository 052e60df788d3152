"""`taskkb ingest` against the naive peer (bench/naive_peer.py), on two corpus shapes.

Usage::

    python bench/bench_shapes.py [--n 20000] [--repeat 2] [--shapes A,B] [--per-file-b 100]
                                 [--workdir /work/perf11] [--naive-xml file|tree] [--keep-db]

Shape A is one tree per file, shape B ``--per-file-b`` (100) trees per file, both written by
``bench/generate_trees.py`` (its ``--trees-per-file``; the same seed, so the same N trees).
For each shape, ``--repeat`` times, alternating which goes first: ``taskkb --db X ingest DIR``
and ``python bench/naive_peer.py Y DIR``, each a whole process on a fresh database, timed
from start to exit (process start, imports and model load included). Reported per shape:
trees/s of each (N / wall seconds; every run, then the mean), taskkb/naive, CPU seconds
(user + system, the process and its workers) and trees per CPU second (the ratio of those
is what is left of the comparison when other work shares the cores), database bytes (the
file with its ``-wal``, ``-shm`` and ``-journal``; taskkb's FAISS index directory apart)
over the input XML bytes, and the peak RSS of the largest process (``wait4``'s
``ru_maxrss``: taskkb's forked workers are not added to the main process). The row counts
are checked after every run. The input files are read once before timing (page cache
warm). ``bench/machine_speed.py`` runs before and after.

Issue 11's size target is printed per shape: ``target = 1.5 * (input XML bytes + 200 * N)``,
against taskkb's database (the SQLite file; and with its index directory, FAISS and lexical
files, added). ``--keep-db`` keeps taskkb's last database of each shape as
``WORKDIR/kb-SHAPE-nN.sqlite`` (and its ``.index``), for query benchmarks.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sqlite3
import statistics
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


def wall(cmd: list[str]) -> float:
    """Wall seconds of one whole process (its output discarded; it must succeed)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def similar_pairs(db: Path, pairs: int, task_id: int, methods: list[str]) -> list[str]:
    """``similar --id`` against ``import numpy``, alternated pair by pair; table rows."""
    numpy_cmd = [PY, "-c", "import numpy"]
    out = []
    for method in methods:
        cmd = [TASKKB, "--db", str(db), "similar", "--id", str(task_id)]
        if method != "default":
            cmd += ["--method", method]
        first = wall(cmd)
        wall(numpy_cmd)
        ours, ref = [], []
        for i in range(pairs):
            if i % 2 == 0:
                ours.append(wall(cmd))
                ref.append(wall(numpy_cmd))
            else:
                ref.append(wall(numpy_cmd))
                ours.append(wall(cmd))
        ratio = statistics.median(a / b for a, b in zip(ours, ref, strict=True))
        print(f"{db.name} similar --id {task_id} ({method}): first {first:.3f} s; median "
              f"{statistics.median(ours):.3f} s (min {min(ours):.3f}, max {max(ours):.3f}); "
              f"import numpy {statistics.median(ref):.3f} s; ratio {ratio:.2f}", flush=True)
        out.append(f"| {db.name} | {method} | {first:.3f} | {statistics.median(ours):.3f} "
                   f"({min(ours):.3f}–{max(ours):.3f}) | {statistics.median(ref):.3f} "
                   f"| **{ratio:.2f}** |")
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
    ap.add_argument("--keep-db", action="store_true",
                    help="keep taskkb's last database per shape as WORKDIR/kb-SHAPE-nN.sqlite")
    ap.add_argument("--similar-pairs", type=int, default=0,
                    help="time similar --id on each kept database: this many pairs")
    ap.add_argument("--similar-only", action="store_true",
                    help="no ingest: time similar --id on the databases of an earlier --keep-db")
    ap.add_argument("--similar-id", type=int, default=123)
    ap.add_argument("--similar-methods", default="default,word",
                    help="comma-separated --method values ('default': none given)")
    args = ap.parse_args()
    if args.similar_only and not args.similar_pairs:
        ap.error("--similar-only needs --similar-pairs")
    args.workdir.mkdir(parents=True, exist_ok=True)
    shapes = {"A": 1, "B": args.per_file_b}
    wanted = [s.strip() for s in args.shapes.split(",") if s.strip()]

    print(f"# taskkb ingest against the naive peer, N = {args.n:,}\n")
    print(f"{code_state()}; load average {os.getloadavg()[0]:.2f}; {os.cpu_count()} CPUs")
    print(f"machine speed before: {machine_speed()}\n")
    rows = []
    for shape in [] if args.similar_only else wanted:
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
                last = tool == "taskkb" and rep == args.repeat - 1
                keep = args.workdir / f"kb-{shape}-n{args.n}.sqlite"
                print(f"shape {shape} run {rep + 1} {tool:6}: {r['wall']:7.1f} s, "
                      f"{args.n / r['wall']:7.0f} trees/s, cpu {r['cpu']:6.1f} s, "
                      f"rss {r['rss']:5.0f} MB, db {r['db'] / 1e6:8.1f} MB"
                      + (f" + index {r['index'] / 1e6:.1f} MB" if r["index"] else ""),
                      flush=True)
                if args.keep_db and last:
                    remove_db(keep)
                    for suffix in ("", "-wal", "-shm", "-journal", ".index"):
                        if os.path.exists(f"{db}{suffix}"):
                            os.replace(f"{db}{suffix}", f"{keep}{suffix}")
                else:
                    remove_db(db)
        rows.append((shape, per_file, files, in_bytes, res))

    if args.similar_pairs:
        methods = [m.strip() for m in args.similar_methods.split(",") if m.strip()]
        print(f"\nsimilar --id, {args.similar_pairs} pairs; machine speed: {machine_speed()}")
        sim_rows = []
        for shape in wanted:
            db = args.workdir / f"kb-{shape}-n{args.n}.sqlite"
            if not db.exists():
                raise SystemExit(f"no {db}: run with --keep-db first")
            sim_rows += similar_pairs(db, args.similar_pairs, args.similar_id, methods)
        print("\n| database | method | first run s | median s (min–max) | import numpy s "
              "| median ratio |\n|---|---|---|---|---|---|")
        print("\n".join(sim_rows))
    print(f"\nmachine speed after: {machine_speed()}; load average {os.getloadavg()[0]:.2f}\n")
    if args.similar_only:
        return 0
    print("| shape | files | input XML | tool | trees/s (runs) | mean trees/s | taskkb / naive "
          "| CPU s | trees per CPU s (taskkb / naive) | db bytes / XML bytes | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for shape, per_file, files, in_bytes, res in rows:
        means = {t: sum(args.n / r["wall"] for r in rs) / len(rs) for t, rs in res.items()}
        for tool in ("taskkb", "naive"):
            rs = res[tool]
            runs = " / ".join(f"{args.n / r['wall']:,.0f}" for r in rs)
            ratio = f"**{means['taskkb'] / means['naive']:.2f}**" if tool == "taskkb" else ""
            cpu = " / ".join(f"{r['cpu']:.1f}" for r in rs)
            per_cpu = {t: sum(args.n / r["cpu"] for r in v) / len(v) for t, v in res.items()}
            eff = f"{per_cpu[tool]:,.0f}" + (
                f" (**{per_cpu['taskkb'] / per_cpu['naive']:.2f}**)" if tool == "taskkb" else "")
            dbr = max(r["db"] for r in rs) / in_bytes
            idx = max(r["index"] for r in rs) / in_bytes
            dbs = f"{dbr:.2f}" + (f" (+{idx:.2f} index)" if idx else "")
            rss = max(r["rss"] for r in rs)
            print(f"| {shape} ({per_file}/file) | {files:,} | {in_bytes / 1e6:.1f} MB | {tool} "
                  f"| {runs} | {means[tool]:,.0f} | {ratio} | {cpu} | {eff} | {dbs} | {rss:.0f} |")
    print("\nIssue 11's size target, 1.5 × (input XML + 200 bytes per tree), against taskkb's "
          "database (largest run):\n")
    print("| shape | input XML bytes | target bytes | db bytes | db / target "
          "| db + index bytes | (db + index) / target |")
    print("|---|---|---|---|---|---|---|")
    for shape, per_file, _files, in_bytes, res in rows:
        target = 1.5 * (in_bytes + 200 * args.n)
        db = max(r["db"] for r in res["taskkb"])
        both = max(r["db"] + r["index"] for r in res["taskkb"])
        print(f"| {shape} ({per_file}/file) | {in_bytes:,} | {target:,.0f} | {db:,} "
              f"| **{db / target:.2f}** | {both:,} | {both / target:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
