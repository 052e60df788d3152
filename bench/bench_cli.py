"""CLI latency benchmark: ``taskkb similar --id N`` and ``taskkb similar FILE``, wall time
with the process start, and where the start-up goes.

Usage::

    python bench/bench_cli.py [--db KB.sqlite --trees DIR] [--n 1000] [--runs 10]

With ``--db`` (a knowledge base made by ``bench/bench_ingest.py --keep-db``, 100,000 tasks
for the issue's target) and ``--trees`` (the directory it was ingested from), those are
used; otherwise ``--n`` trees are generated and ingested into a temporary knowledge base
first (a quick check). Each command is run once to warm up (the first run may build and
save the index), then ``--runs`` times; the median wall time (``time.perf_counter`` around
``subprocess.run``) is reported with the min and max. The tree-file query uses a stored
file and a new tree written for the occasion.

Breakdown: the same commands under ``python -X importtime`` (cumulative import time of each
top-level package) and under ``cProfile`` (inclusive time of the steps), and reference
start-ups (``python -c pass``, ``taskkb --version``).
"""

from __future__ import annotations

import argparse
import os
import platform
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchutil import code_state  # noqa: E402

TARGET_ID_S = 0.5
TARGET_FILE_S = 2.0


def taskkb_exe() -> str:
    """The console script itself (not a pyenv shim: a Python file, for -X importtime)."""
    beside = Path(sys.executable).with_name("taskkb")
    if beside.exists():
        return str(beside)
    exe = shutil.which("taskkb")
    if exe is None:
        raise SystemExit("taskkb is not on PATH: pip install -e . first")
    return exe


# The checkout first on the path: the commands run this code even if another engineer's test
# has just installed a wheel of an older state into site-packages.
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def wall(cmd: Sequence[str], runs: int) -> tuple[float, list[float], str]:
    """Warm-up run, then ``runs`` timed runs; (first-run seconds, run seconds, last stdout)."""
    def once() -> tuple[float, str]:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=ENV)
        took = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-400:]}")
        return took, proc.stdout

    first, _ = once()
    times, out = [], ""
    for _ in range(runs):
        t, out = once()
        times.append(t)
    return first, times, out


def importtime(cmd: Sequence[str], top: int = 12) -> list[tuple[str, float, float]]:
    """(package, cumulative ms, self ms) per package of a command's imports.

    A package's cumulative time is counted where it is entered from another package (or
    from the top), so ``sqlalchemy`` is listed on its own although ``taskkb.store`` imports
    it; the rows overlap (``taskkb`` includes the ``sqlalchemy`` it imports) and do not add up.
    """
    proc = subprocess.run([sys.executable, "-X", "importtime", *cmd], capture_output=True,
                          text=True, check=False, env=ENV)
    entries: list[tuple[int, str, float, float]] = []  # (depth, module, self ms, cum ms)
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        parts = line[len("import time:"):].split("|")
        try:
            self_us, cum_us = int(parts[0]), int(parts[1])
        except ValueError:
            continue
        name = parts[2][1:]  # one space of separator, then two per level of nesting
        depth = (len(name) - len(name.lstrip(" "))) // 2
        entries.append((depth, name.strip(), self_us / 1e3, cum_us / 1e3))
    agg: dict[str, list[float]] = {}
    ancestors: dict[int, str] = {}
    for depth, module, self_ms, cum_ms in reversed(entries):  # parents before children
        ancestors[depth] = module
        pkg = module.split(".")[0]
        parent = ancestors.get(depth - 1, "").split(".")[0] if depth else None
        a = agg.setdefault(pkg, [0.0, 0.0])
        a[1] += self_ms
        if pkg != parent:
            a[0] += cum_ms
    rows = sorted(((k, v[0], v[1]) for k, v in agg.items()), key=lambda r: -r[1])
    return rows[:top]


STEPS: tuple[tuple[str, str, str], ...] = (
    ("taskkb.cli main (everything after the interpreter's start)", "taskkb/cli.py", "main"),
    ("quick.similar_by_id (SQLite read-only path, no SQLAlchemy)", "taskkb/quick.py",
     "similar_by_id"),
    ("KnowledgeBase.__init__ (open the store, schema check)", "taskkb/kb/__init__.py", "__init__"),
    ("load_word_vectors (GloVe: memmap + vocabulary)", "taskkb/encoders/words.py",
     "load_word_vectors"),
    ("  manifest_checksum (model identity)", "taskkb/encoders/identity.py",
     "manifest_checksum"),
    ("KnowledgeBase.query_vector", "taskkb/kb/queries.py", "query_vector"),
    ("  WordMethod.embed (a tree file)", "taskkb/methods/word.py", "embed"),
    ("pick_tree (read the query file)", "taskkb/api.py", "pick_tree"),
    ("KnowledgeBase.search_vector", "taskkb/kb/queries.py", "search_vector"),
    ("  KnowledgeBase.sync_index", "taskkb/kb/indexes.py", "sync_index"),
    ("    VectorIndex.load (read + deserialise the index file)", "taskkb/index.py", "load"),
    ("    Store.revision", "taskkb/store/reads.py", "revision"),
    ("  VectorIndex.search", "taskkb/index.py", "search"),
    ("  Store.get_tasks (result rows)", "taskkb/store/reads.py", "get_tasks"),
)


def profile(cmd: Sequence[str], workdir: Path) -> tuple[float, list[tuple[str, float]]]:
    """cProfile of a command: total and inclusive seconds of the steps."""
    out = workdir / f"cli-{time.monotonic_ns()}.prof"
    subprocess.run([sys.executable, "-m", "cProfile", "-o", str(out), *cmd],
                   capture_output=True, text=True, check=True, env=ENV)
    stats = pstats.Stats(str(out))
    raw = stats.stats  # type: ignore[attr-defined]
    total = stats.total_tt  # type: ignore[attr-defined]
    steps = []
    for label, file_end, func in STEPS:
        ct = sum(v[3] for k, v in raw.items() if k[2] == func and k[0].endswith(file_end))
        steps.append((label, ct))
    return total, steps


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def ms(x: float) -> str:
    return f"{x * 1e3:,.0f}"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", type=Path, help="knowledge base (default: build one of --n trees)")
    ap.add_argument("--trees", type=Path, help="the directory the knowledge base came from")
    ap.add_argument("--n", type=int, default=1000, help="trees for a generated knowledge base")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--no-breakdown", action="store_true")
    args = ap.parse_args(argv)

    from generate_trees import file_xml, generate, load_vocabulary

    exe = taskkb_exe()
    work = Path(tempfile.mkdtemp(prefix="taskkb-cli-bench-"))
    try:
        vocab = load_vocabulary("auto")
        if args.db is None:
            trees = work / "trees"
            for _ in generate(trees, args.n, vocab=vocab):
                pass
            db = work / "kb.sqlite"
            subprocess.run([exe, "--db", str(db), "ingest", str(trees), "--json"], check=True,
                           capture_output=True, env=ENV)
        else:
            db = args.db
            trees = args.trees
            if trees is None:
                raise SystemExit("--trees DIR is needed with --db (for a stored query file)")
        stored_file = min(trees.rglob("*.xml"))
        new_file = work / "new_query.xml"
        new_file.write_text(file_xml(9_999_999, 1, 0, vocab, 0.5)[0], encoding="utf-8")

        import sqlite3

        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        n_tasks, max_id = con.execute("SELECT count(*), max(id) FROM tasks").fetchone()
        con.close()
        print(f"# CLI benchmark: knowledge base {db} with {n_tasks:,} tasks\n")
        print(f"python {platform.python_version()}, {code_state()}, load "
              f"{os.getloadavg()[0]:.2f} on "
              f"{os.cpu_count()} cores, {args.runs} runs after one warm-up run\n")

        query_id = str(max(1, max_id // 2))
        base = [exe, "--db", str(db), "similar"]
        cases = [
            ("python -c pass (interpreter start)", [sys.executable, "-c", "pass"], None),
            ("taskkb --version (click + taskkb.cli import)", [exe, "--version"], None),
            (f"taskkb similar --id {query_id}", [*base, "--id", query_id], TARGET_ID_S),
            (f"taskkb similar --id {query_id} --json", [*base, "--id", query_id, "--json"],
             TARGET_ID_S),
            ("taskkb similar STORED_FILE.xml", [*base, str(stored_file)], TARGET_FILE_S),
            ("taskkb similar NEW_FILE.xml", [*base, str(new_file)], TARGET_FILE_S),
        ]
        on_path = shutil.which("taskkb")
        if on_path and Path(on_path).resolve() != Path(exe).resolve():
            cases.insert(3, (f"taskkb similar --id {query_id}, via {on_path} (PATH)",
                             [on_path, *base[1:], "--id", query_id], TARGET_ID_S))
        rows = []
        for label, cmd, target in cases:
            first, times, _ = wall(cmd, args.runs)
            med = statistics.median(times)
            verdict = "" if target is None else ("met" if med < target else "MISSED")
            rows.append([label, ms(first), ms(med), ms(min(times)), ms(max(times)),
                         "" if target is None else ms(target), verdict])
            print(f"  {label}: median {med * 1e3:.0f} ms", file=sys.stderr, flush=True)
        print(md_table(["command", "first run ms", "median ms", "min ms", "max ms",
                        "target ms", ""], rows))
        print(f"\nSTORED_FILE = {stored_file}; NEW_FILE = a generated tree not in the base")

        if not args.no_breakdown:
            for label, cmd in (("similar --id", [*base, "--id", query_id]),
                               ("similar NEW_FILE.xml", [*base, str(new_file)])):
                print(f"\n## where the time of `taskkb {label}` goes\n")
                print("python -X importtime, by package (cumulative where entered: rows "
                      "overlap):\n")
                imports = importtime(cmd)
                print(md_table(["package", "cumulative ms", "self ms"],
                               [[p, f"{c:.0f}", f"{s:.0f}"] for p, c, s in imports]))
                print(f"\nall imports (sum of self times): {sum(x for _, _, x in imports):,.0f}"
                      " ms")
                total, steps = profile(cmd, work)
                print(f"\ncProfile ({total:.2f} s of profiled Python, imports included):\n")
                print(md_table(["step (inclusive)", "ms"], [[lbl, ms(t)] for lbl, t in steps]))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
