"""Ingestion benchmark: parse-only floor, end-to-end ``KnowledgeBase.ingest``, and a profile.

Usage::

    python bench/bench_ingest.py [--trees DIR] [--n N] [--batch-size 200[,1000,...]]
                                 [--profile N] [--cli] [--keep-db PATH] [--repeat R]

Without ``--trees``, ``--n`` trees are generated into a temporary directory first
(``bench/generate_trees.py``, seed 0); with it, the first ``--n`` files of DIR (sorted) are
used (all of them when ``--n`` is not given). Quick check: ``python bench/bench_ingest.py
--n 1000``.

What is timed, on the same files (warm page cache: each file is read once before):

* ``lxml``: ``lxml.etree.fromstring(path.read_bytes())``, the raw parser, for reference;
* ``read_file``: :func:`taskkb.formats.read_file`, the project's reader (bounded read,
  encoding checks, safe lxml parse, trees built): the parse-only floor;
* ``ingest``: ``KnowledgeBase(fresh SQLite file).ingest(files, methods=("word",))`` with the
  word method: files to committed rows and a saved index; the store's open (schema
  migration of the new file) and the word-vector load are timed apart;
* ``cli`` (``--cli``): ``taskkb --db NEW ingest FILES... --json`` as a subprocess;
* ``--profile N``: cProfile of an ``ingest`` of the first N files (read in this process,
  ``jobs=0``: no worker processes), self time grouped by stage
  (C functions charged to the stage of their caller), and the inclusive time of the
  pipeline's steps.

``--batch-size 200,1000`` and ``--jobs default,0`` time each combination (``--jobs`` only
where ``KnowledgeBase.ingest`` takes it).

Prints markdown tables.
"""

from __future__ import annotations

import argparse
import cProfile
import inspect
import os
import platform
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchutil import code_state  # noqa: E402


def tree_files(directory: Path, n: int | None) -> list[Path]:
    """The first ``n`` tree files of a directory, in the order ``taskkb ingest`` reads them."""
    from taskkb.sources import expand

    files = [Path(s.path) for s in expand([str(directory)]) if s.path is not None]
    return files[:n] if n is not None else files


def compact_inputs(files: Sequence[Path]) -> list[str]:
    """The files as ``ingest`` inputs: a directory when all its tree files are in, else the
    files themselves (a long list of files costs ``ingest`` a manifest look-up each)."""
    by_dir: dict[Path, list[Path]] = defaultdict(list)
    for f in files:
        by_dir[f.parent].append(f)
    out: list[str] = []
    for d, fs in by_dir.items():
        whole = {p for p in d.iterdir() if p.suffix.lower() in (".xml", ".json")}
        out.extend([str(d)] if whole == set(fs) else [str(f) for f in fs])
    return out


def load_avg() -> str:
    """The 1-minute load average and core count: how contended the machine was."""
    try:
        one = os.getloadavg()[0]
    except OSError:
        return "?"
    return f"{one:.2f} on {os.cpu_count()} cores"


def time_lxml(files: Sequence[Path]) -> tuple[float, int]:
    """Raw lxml parse of every file; returns seconds and the ``<BehaviorTree>`` count."""
    from lxml import etree

    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
    trees = 0
    t0 = time.perf_counter()
    for f in files:
        root = etree.fromstring(f.read_bytes(), parser)
        trees += sum(1 for _ in root.iterchildren("BehaviorTree"))
    return time.perf_counter() - t0, trees


def time_read_file(files: Sequence[Path]) -> tuple[float, int, int]:
    """The project's reader on every file; seconds, trees, nodes."""
    from taskkb.formats import read_file

    trees = nodes = 0
    t0 = time.perf_counter()
    for f in files:
        doc = read_file(f)
        trees += len(doc.trees)
    took = time.perf_counter() - t0
    for f in files[:2000]:
        nodes += sum(t.root.size() for t in read_file(f).trees)
    return took, trees, nodes


def time_ingest(files: Sequence[Path], workdir: Path, batch_size: int,
                profile: cProfile.Profile | None = None,
                directory: Path | None = None, workers: int | None = None) -> dict[str, float]:
    """A fresh knowledge base, then ``ingest`` of the files (of ``directory``, given as one
    input, when every file of it is used); the phases' seconds and counts."""
    from taskkb.kb import KnowledgeBase

    db = workdir / f"ingest-{batch_size}-{len(files)}-{time.monotonic_ns()}.sqlite"
    kwargs = {}
    if workers is not None and "jobs" in inspect.signature(KnowledgeBase.ingest).parameters:
        kwargs["jobs"] = workers  # processes that read and embed (newer code only)
    t0 = time.perf_counter()
    kb = KnowledgeBase(db)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    kb.method("word").identity  # noqa: B018 - loads the word vectors (timed apart)
    t_model = time.perf_counter() - t0
    names = [str(directory)] if directory is not None else compact_inputs(files)
    if profile is not None:
        profile.enable()
    t0 = time.perf_counter()
    report = kb.ingest(names, methods=("word",), batch_size=batch_size, **kwargs)
    took = time.perf_counter() - t0
    if profile is not None:
        profile.disable()
    index = kb.sync_index("word")
    index_files = list((db.parent / (db.name + ".index")).glob("*.faiss"))
    out = {
        "open": t_open, "model": t_model, "ingest": took, "stored": report.stored,
        "rejected": len(report.rejected), "rows": kb.count(), "indexed": len(index),
        "index_saved": bool(index_files),
        "db_mb": (db.stat().st_size + sum(p.stat().st_size for p in db.parent.glob(
            db.name + "-wal"))) / 1e6,
        "db": str(db), "workers": kwargs.get("jobs"),
    }
    kb.close()
    return out


def time_cli(files: Sequence[Path], directory: Path | None, workdir: Path,
             batch_size: int) -> tuple[float, str]:
    """``taskkb ingest`` as a subprocess (the directory when every file of it is used)."""
    db = workdir / f"cli-{time.monotonic_ns()}.sqlite"
    exe = str(Path(sys.executable).with_name("taskkb"))
    if not Path(exe).exists():
        exe = shutil.which("taskkb") or "taskkb"
    if directory is not None:
        args = [exe, "--db", str(db), "ingest", str(directory)]
    else:
        args = [exe, "--db", str(db), "ingest", *map(str, files)]
    args += ["--method", "word", "--batch-size", str(batch_size), "--json"]
    # The checkout first on the path: the command runs this code even if another engineer's
    # test has just installed a wheel of an older state into site-packages.
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, check=False, env=env)
    took = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.strip()[-500:])
    shown = " ".join(args[:4]) + (" ..." if directory is None else "") + " " + " ".join(args[-5:])
    return took, shown


# -- profile grouping ---------------------------------------------------------------------

STAGES = (
    "read+parse", "paths+stat", "tree building", "canonical JSON+hash", "embedding", "SQL",
    "index", "kb glue", "other",
)


def stage_of(filename: str, func: str) -> str | None:
    """The stage a Python function belongs to (None: a C function, charged to its caller)."""
    f = filename.replace("\\", "/")
    if filename == "~":
        name = func
        if "sqlite3" in name:
            return "SQL"
        if "lxml" in name or "etree" in name:
            return "read+parse"
        if "faiss" in name or "swig" in name.lower():
            return "index"
        if "_hashlib" in name or "sha256" in name or "hexdigest" in name:
            return "canonical JSON+hash"
        if "json" in name:
            return "canonical JSON+hash"
        if "posix." in name and "stat" in name:
            return "paths+stat"
        if "io.open" in name or "BufferedReader" in name or "of '_io." in name:
            return "read+parse"
        return None
    if f.startswith("<frozen importlib"):
        return None  # function-level imports: charged to the importing function's stage
    if "/taskkb/formats/" in f or "/lxml/" in f:
        return "read+parse"
    if f.endswith(("taskkb/sources.py", "/pathlib.py", "posixpath.py", "genericpath.py",
                   "<frozen posixpath>", "<frozen genericpath>")):
        return "paths+stat"
    if f.endswith("taskkb/tree.py"):
        if func in ("to_dict", "canonical_json", "content_hash"):
            return "canonical JSON+hash"
        return "tree building"
    if f.endswith("taskkb/catalog.py"):
        return "tree building"
    if "/json/" in f or "hashlib" in f:
        return "canonical JSON+hash"
    if ("/taskkb/methods/" in f or "/taskkb/encoders/" in f or f.endswith("taskkb/text.py")
            or "/scipy/" in f or "/numpy/" in f):
        return "embedding"
    if "/sqlalchemy/" in f or "/taskkb/store/" in f or "sqlite3" in f:
        return "SQL"
    if f.endswith("taskkb/index.py") or "/faiss/" in f:
        return "index"
    if "/taskkb/kb/" in f:
        return "kb glue"
    return "other"


def group_profile(stats: pstats.Stats) -> tuple[dict[str, float], float, dict[str, str]]:
    """Self time per stage; a C function's self time is split over its callers' stages in
    proportion to the calls it received from each (walking up through other C callers)."""
    raw = stats.stats  # type: ignore[attr-defined]
    memo: dict[tuple, dict[str, float]] = {}

    def shares(func: tuple, depth: int = 0) -> dict[str, float]:
        if func in memo:
            return memo[func]
        stage = stage_of(func[0], func[2])
        if stage is not None:
            memo[func] = {stage: 1.0}
            return memo[func]
        callers = raw[func][4] if func in raw else {}
        total = sum(v[1] for v in callers.values()) or 1
        out: dict[str, float] = defaultdict(float)
        if not callers or depth > 20:
            out["other"] = 1.0
        for caller, v in callers.items():
            for st, w in shares(caller, depth + 1).items():
                out[st] += w * v[1] / total
        memo[func] = dict(out)
        return memo[func]

    grouped: dict[str, float] = defaultdict(float)
    per_func: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for func, (_cc, _nc, tt, _ct, _callers) in raw.items():
        for st, w in shares(func).items():
            grouped[st] += tt * w
            per_func[st].append((tt * w, _short(func)))
    tops = {st: ", ".join(f"{name} {t:.2f}" for t, name in sorted(fs, reverse=True)[:3])
            for st, fs in per_func.items()}
    return dict(grouped), sum(v[2] for v in raw.values()), tops


def _short(func: tuple) -> str:
    fname, line, name = func
    if fname == "~":
        return name.replace("<built-in method ", "").replace("<method ", "").rstrip(">")
    short = fname.split("site-packages/")[-1].split("/work/main/")[-1].split("python3.11/")[-1]
    return f"{short}:{line}({name})"


STEPS: tuple[tuple[str, str, str], ...] = (
    ("ingestion.read_source (bounded read + read_text)", "taskkb/ingestion.py", "read_source"),
    ("  safexml.parse_xml (lxml parse + checks)", "taskkb/formats/safexml.py", "parse_xml"),
    ("ingestion.prepare_trees (canonical JSON + hash + vectors)", "taskkb/ingestion.py",
     "prepare_trees"),
    ("  WordMethod.embed", "taskkb/methods/word.py", "embed"),
    ("KnowledgeBase._link_batch (sub-trees)", "taskkb/kb/__init__.py", "_link_batch"),
    ("Transaction.add_tasks (dedup plan + INSERT)", "taskkb/store/writes/tasks.py", "add_tasks"),
    ("Transaction.prune_source(s)", "taskkb/store/writes/tasks.py", "prune_source|prune_sources"),
    ("Transaction.put_vectors", "taskkb/store/writes/vectors.py", "put_vectors"),
    ("Transaction.set_refs_many", "taskkb/store/writes/vectors.py", "set_refs_many"),
    ("KnowledgeBase._update_dependents", "taskkb/kb/__init__.py", "_update_dependents"),
    ("Store.transaction (BEGIN IMMEDIATE ... COMMIT)", "taskkb/store/facade.py", "transaction"),
    ("KnowledgeBase.sync_index (build + save)", "taskkb/kb/indexes.py", "sync_index"),
    ("Store.unresolved_refs", "taskkb/store/reads.py", "unresolved_refs"),
)


def step_times(stats: pstats.Stats) -> list[tuple[str, float, int]]:
    """Inclusive seconds of the pipeline's steps (their own calls, not recursive ones)."""
    raw = stats.stats  # type: ignore[attr-defined]
    out = []
    for label, file_end, func in STEPS:
        ct = 0.0
        calls = 0
        for (fname, _line, name), (_cc, nc, _tt, cum, _callers) in raw.items():
            if name in func.split("|") and fname.replace("\\", "/").endswith(file_end):
                ct += cum
                calls += nc
        out.append((label, ct, calls))
    return out


def top_functions(stats: pstats.Stats, n: int = 15) -> list[tuple[str, float, int]]:
    raw = stats.stats  # type: ignore[attr-defined]
    rows = [(_short(func), v[2], v[1]) for func, v in raw.items()]
    rows.sort(key=lambda r: -r[1])
    return rows[:n]


# -- main -----------------------------------------------------------------------------------


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def best_of(repeat: int, fn: Callable[[], tuple]) -> tuple:
    """Run ``fn`` ``repeat`` times; the fastest run (its first element is seconds) and all."""
    runs = [fn() for _ in range(repeat)]
    return min(runs, key=lambda r: r[0]), [r[0] for r in runs]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trees", type=Path, help="directory of tree files (default: generate)")
    ap.add_argument("--n", type=int, help="number of trees/files (default: all; 1000 generated)")
    ap.add_argument("--batch-size", default="200", help="files per transaction; a list a,b,c "
                    "runs each")
    ap.add_argument("--jobs", "--workers", dest="workers", default="default",
                    help="processes that read and embed (ingest's jobs=, where supported): "
                    "a list such as default,0")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="profile an ingest of the first N files, read in this process "
                    "(jobs=0) so the profiler sees it (0: no profile)")
    ap.add_argument("--cli", action="store_true", help="also time 'taskkb ingest'")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each parse timing")
    ap.add_argument("--workdir", type=Path, help="where the databases go (default: a temp dir)")
    ap.add_argument("--keep-db", type=Path, help="copy the (first) ingested database here")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="taskkb-bench-", dir=args.workdir))
    try:
        if args.trees is None:
            from generate_trees import generate, load_vocabulary

            n = args.n or 1000
            directory = work / "trees"
            for _ in generate(directory, n, vocab=load_vocabulary("auto")):
                pass
            files = tree_files(directory, None)
        else:
            directory = args.trees
            files = tree_files(directory, args.n)
        whole_dir = directory if args.n is None or args.trees is None else None
        n_files = len(files)
        total_bytes = sum(f.stat().st_size for f in files)  # also warms the page cache
        for f in files:
            f.read_bytes()
        print(f"# ingest benchmark: {n_files} files ({total_bytes / 1e6:.1f} MB) from "
              f"{directory}\n")
        print(f"python {platform.python_version()}, {code_state()}, load before: "
              f"{load_avg()}\n")

        print(md_table(["what", "files", "trees", "seconds", "trees/s", "notes"], []),
              flush=True)

        def row(*cells: object) -> None:
            print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)

        (t_lxml, trees_lxml), lxml_runs = best_of(args.repeat, lambda: time_lxml(files))
        row("lxml.etree.fromstring (raw parser, reference)", n_files, trees_lxml,
            f"{t_lxml:.2f}", f"{trees_lxml / t_lxml:,.0f}",
            "runs " + " / ".join(f"{x:.2f}" for x in lxml_runs))
        (t_read, trees, nodes), read_runs = best_of(args.repeat, lambda: time_read_file(files))
        row("taskkb.formats.read_file (parse-only floor)", n_files, trees, f"{t_read:.2f}",
            f"{trees / t_read:,.0f}", "runs " + " / ".join(f"{x:.2f}" for x in read_runs))
        results = []
        for bs, w in [(int(b), None if w == "default" else int(w))
                      for b in args.batch_size.split(",") for w in args.workers.split(",")]:
            r = time_ingest(files, work, bs, directory=whole_dir, workers=w)
            results.append((bs, r))
            inputs = [str(whole_dir)] if whole_dir is not None else compact_inputs(files)
            given = ("the directory" if whole_dir is not None else
                     f"{len(inputs)} directories" if len(inputs) < len(files) else
                     "a list of files")
            procs = "" if r["workers"] is None else f", jobs {r['workers']}"
            row(f"KnowledgeBase.ingest({given}), word, batch {bs}{procs}",
                n_files, r["stored"],
                f"{r['ingest']:.2f}", f"{r['stored'] / r['ingest']:,.0f}",
                f"store open {r['open']:.2f} s and word vectors {r['model']:.2f} s before")
        cli_cmd = None
        if args.cli:
            bs = results[0][0]
            try:
                t_cli, cli_cmd = time_cli(files, whole_dir, work, bs)
                row(f"taskkb ingest --batch-size {bs} (process, end-to-end)", n_files, trees,
                    f"{t_cli:.2f}", f"{trees / t_cli:,.0f}", "process start included")
            except RuntimeError as exc:
                print(f"taskkb ingest failed: {exc}", flush=True)
        print(f"\nnodes per tree (first 2000 files): {nodes / min(2000, n_files):.1f}; "
              f"load after: {load_avg()}")
        for bs, r in results:
            ok = r["rows"] == r["stored"] == r["indexed"] == trees and r["index_saved"]
            procs = "" if r["workers"] is None else f", jobs {r['workers']}"
            print(f"batch {bs}{procs}: rows {r['rows']}, indexed "
                  f"{r['indexed']}, rejected {r['rejected']}, index saved "
                  f"{r['index_saved']}, database {r['db_mb']:.0f} MB: "
                  f"{'consistent' if ok else 'INCONSISTENT'}")
        best = max(results, key=lambda x: x[1]["stored"] / x[1]["ingest"])[1]
        rate = best["stored"] / best["ingest"]
        print(f"\nend-to-end {rate:,.0f} trees/s = {rate / (trees / t_read):.0%} of the "
              f"parse-only floor ({trees / t_read:,.0f} trees/s); target 5,000 trees/s: "
              f"{'met' if rate >= 5000 else 'MISSED'}")
        if cli_cmd:
            print(f"cli command: {cli_cmd}")
        if args.keep_db is not None:
            src = Path(results[0][1]["db"])
            kb_copy(src, args.keep_db)
            print(f"kept the database as {args.keep_db}")

        if args.profile:
            sub = files[: args.profile]
            prof = cProfile.Profile()
            r = time_ingest(sub, work, results[0][0], profile=prof, workers=0)
            stats = pstats.Stats(prof)
            grouped, total, tops = group_profile(stats)
            print(f"\n## profile: ingest of {len(sub)} files, batch {results[0][0]} "
                  f"(cProfile; {r['ingest']:.2f} s under the profiler)\n")
            print(md_table(["stage (self time)", "seconds", "share", "biggest functions"],
                           [[s, f"{grouped.get(s, 0):.2f}", f"{grouped.get(s, 0) / total:.0%}",
                             tops.get(s, "")] for s in STAGES]))
            print()
            print(md_table(["step (inclusive)", "seconds", "share", "calls"],
                           [[label, f"{ct:.2f}", f"{ct / total:.0%}", calls]
                            for label, ct, calls in step_times(stats)]))
            print()
            print(md_table(["function (self time)", "seconds", "calls"],
                           [[name, f"{tt:.2f}", nc] for name, tt, nc in top_functions(stats)]))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def kb_copy(src: Path, dest: Path) -> None:
    """Copy a SQLite knowledge base (after a checkpoint) and its index directory."""
    import sqlite3

    con = sqlite3.connect(src)
    try:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        con.close()
    dest.parent.mkdir(parents=True, exist_ok=True)
    for old in (dest, dest.with_name(dest.name + "-wal"), dest.with_name(dest.name + "-shm")):
        old.unlink(missing_ok=True)
    shutil.copy2(src, dest)
    src_index = src.with_name(src.name + ".index")
    dest_index = dest.with_name(dest.name + ".index")
    shutil.rmtree(dest_index, ignore_errors=True)
    if src_index.is_dir():
        shutil.copytree(src_index, dest_index)


if __name__ == "__main__":
    raise SystemExit(main())
