"""Load on ``taskkb serve``: concurrent HTTP clients against a large knowledge base.

Usage::

    python bench/bench_server.py --db /tmp/tkb-srv/kb.sqlite [--clients 8] [--requests 4000]
        [--methods hybrid,word,lexical] [--mixed-seconds 60] [--ingest-trees 10000]

A ``taskkb serve`` process on a free localhost port (its own process: the clients' Python
does not share its GIL), then:

1. **reads**: ``--clients`` threads, each with one keep-alive ``httpx.Client``, ask
   ``POST /api/similar {"id": N}`` for random stored ids (seeded) until ``--requests`` are
   done, per method; latency measured at the client (p50, p99), requests per second over the
   phase; ``GET /api/health`` the same way as the floor of the HTTP stack;
2. **in process**: ``KnowledgeBase.similar(id)`` for the same ids in this process, one
   thread, per method (where the time goes without HTTP);
3. **reads during an ingest** (``--mixed-seconds``): the same read clients for that long
   while one more client uploads ``--ingest-trees`` new trees through ``POST /api/ingest``
   (``--per-request`` one-tree files per request); every failed request (transport error or
   a status other than 200) is counted.

The knowledge base is changed by phase 3 (it grows by the ingested trees): run it on a copy.
Prints markdown tables, the machine's speed (``bench/machine_speed.py``) before and after,
and the load average.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchutil import code_state
from machine_speed import loop_seconds

TOKEN = "bench-token-" + "x" * 24


@dataclass
class Phase:
    """What one phase measured at the client."""

    latencies: list[float] = field(default_factory=list)
    failures: int = 0
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)

    def row(self, name: str) -> str:
        lat = np.array(self.latencies) * 1000
        p50, p99 = (np.percentile(lat, [50, 99]) if len(lat) else (float("nan"),) * 2)
        rate = len(lat) / self.seconds if self.seconds else 0.0
        return (f"| {name} | {len(lat)} | {p50:.2f} | {p99:.2f} | {rate:.0f} | "
                f"{self.failures} |")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(db: str, workers: int = 1) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "TASKKB_TOKEN": TOKEN}
    proc = subprocess.Popen([sys.executable, "-m", "taskkb.cli", "--db", db, "serve",
                             "--port", str(port), "--no-access-log", "--log-level", "warning",
                             "--workers", str(workers)],
                            env=env, stdout=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    start = time.monotonic()
    while True:
        if proc.poll() is not None:
            raise SystemExit("taskkb serve exited")
        try:
            if httpx.get(url + "/api/health", timeout=5).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() - start > 900:
            proc.kill()
            raise SystemExit("taskkb serve did not start within 15 minutes")
        time.sleep(0.5)
    print(f"server ready in {time.monotonic() - start:.1f} s (warm-up: models and indexes)")
    return proc, url


def read_clients(url: str, clients: int, ids: list[int], method: str, *,
                 total: int | None = None, until: threading.Event | None = None,
                 path: str = "/api/similar") -> Phase:
    """``clients`` threads asking until ``total`` requests are done or ``until`` is set."""
    phase = Phase()
    lock = threading.Lock()
    counter = iter(range(10**9))

    def work(seed: int) -> None:
        rng = random.Random(seed)
        mine: list[float] = []
        failures = 0
        errors: list[str] = []
        with httpx.Client(base_url=url, timeout=60) as http:
            while True:
                with lock:
                    n = next(counter)
                if total is not None and n >= total:
                    break
                if until is not None and until.is_set():
                    break
                body = {"id": rng.choice(ids), "k": 10, "method": method}
                t0 = time.perf_counter()
                try:
                    r = (http.post(path, json=body) if path == "/api/similar"
                         else http.get(path))
                    ok = r.status_code == 200
                    if not ok:
                        errors.append(f"{r.status_code} {r.text[:200]}")
                except httpx.HTTPError as exc:
                    ok = False
                    errors.append(repr(exc))
                took = time.perf_counter() - t0
                if ok:
                    mine.append(took)
                else:
                    failures += 1
        with lock:
            phase.latencies.extend(mine)
            phase.failures += failures
            phase.errors.extend(errors[:5])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    phase.seconds = time.perf_counter() - t0
    return phase


def ingest_client(url: str, trees: int, per_request: int, stop: threading.Event,
                  out: dict) -> None:
    """Upload ``trees`` new generated trees, ``per_request`` one-tree files a request."""
    from generate_trees import builtin_vocabulary, file_xml

    vocab = builtin_vocabulary()
    sent = failures = added = 0
    latencies: list[float] = []
    first = 500_000  # ids and seeds unlike the stored ones
    with httpx.Client(base_url=url, timeout=600,
                      headers={"Authorization": f"Bearer {TOKEN}"}) as http:
        while sent < trees and not stop.is_set():
            files = []
            for i in range(first + sent, first + min(trees, sent + per_request)):
                text, _ = file_xml(i, 1, 11, vocab, 0.5)
                files.append(("files", (f"bench/{i}.xml", text.encode())))
            t0 = time.perf_counter()
            try:
                r = http.post("/api/ingest", files=files)
                if r.status_code == 200:
                    added += r.json()["added"]
                else:
                    failures += 1
                    out.setdefault("errors", []).append(r.text[:200])
            except httpx.HTTPError as exc:
                failures += 1
                out.setdefault("errors", []).append(repr(exc))
            latencies.append(time.perf_counter() - t0)
            sent += len(files)
    out.update(sent=sent, added=added, failures=failures, latencies=latencies)


def in_process(db: str, ids: list[int], methods: list[str], n: int) -> list[str]:
    """``KnowledgeBase.similar(id)`` timed in this process, per method."""
    from taskkb.kb import KnowledgeBase

    rows = []
    with KnowledgeBase(db) as kb:
        for method in methods:
            kb.similar(ids[0], 10, method=method)  # load the indexes
            took = []
            for task_id in ids[:n]:
                t0 = time.perf_counter()
                kb.similar(task_id, 10, method=method)
                took.append(time.perf_counter() - t0)
            lat = np.array(took) * 1000
            rows.append(f"| KnowledgeBase.similar, {method} | {len(lat)} | "
                        f"{np.percentile(lat, 50):.2f} | {np.percentile(lat, 99):.2f} | "
                        f"{len(lat) / sum(took):.0f} | 0 |")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", required=True, help="the knowledge base (changed by the mixed "
                                                "phase: use a copy)")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--workers", type=int, default=1, help="taskkb serve --workers")
    ap.add_argument("--requests", type=int, default=4000, help="per method, phase 1")
    ap.add_argument("--methods", default="hybrid,word,lexical")
    ap.add_argument("--in-process", type=int, default=300, help="queries per method, phase 2")
    ap.add_argument("--mixed-seconds", type=float, default=60.0)
    ap.add_argument("--mixed-method", default="hybrid")
    ap.add_argument("--ingest-trees", type=int, default=10_000)
    ap.add_argument("--per-request", type=int, default=100)
    args = ap.parse_args()
    methods = args.methods.split(",")

    print(f"# bench_server ({code_state()}), {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}")
    print(f"machine speed before: {loop_seconds():.2f} s (bench/machine_speed.py loop)")
    proc, url = start_server(args.db, args.workers)
    try:
        total = httpx.get(url + "/api/tasks", params={"limit": 1}).json()["total"]
        listing = httpx.get(url + "/api/tasks", params={"limit": 1000, "offset": 0}).json()
        rng = random.Random(0)
        ids = [t["id"] for t in listing["tasks"]]
        for offset in rng.sample(range(0, max(total - 1000, 1)), 20):
            page = httpx.get(url + "/api/tasks", params={"limit": 1000, "offset": offset})
            ids.extend(t["id"] for t in page.json()["tasks"])
        ids = sorted(set(ids))
        print(f"{total} tasks; querying {len(ids)} distinct ids at random\n")
        print(f"| what ({args.clients} clients, keep-alive) | requests | p50 ms | p99 ms | "
              "req/s | failed |")
        print("|---|---|---|---|---|---|")
        read_clients(url, args.clients, ids, "hybrid", total=200, path="/api/health")
        print(read_clients(url, args.clients, ids, "hybrid", total=args.requests,
                           path="/api/health").row("GET /api/health"), flush=True)
        for method in methods:
            read_clients(url, args.clients, ids, method, total=100)  # warm
            phase = read_clients(url, args.clients, ids, method, total=args.requests)
            print(phase.row(f"POST /api/similar by id, {method}"), flush=True)
            for e in phase.errors[:3]:
                print(f"  error: {e}")
        single = read_clients(url, 1, ids, args.mixed_method, total=min(500, args.requests))
        print(single.row(f"POST /api/similar by id, {args.mixed_method}, 1 client"))
        if args.in_process:
            # The server idles meanwhile; this process measures the library alone.
            for row in in_process(args.db, ids, methods, args.in_process):
                print(row, flush=True)
        if args.mixed_seconds > 0:
            stop, done = threading.Event(), threading.Event()
            out: dict = {}
            writer = threading.Thread(target=ingest_client, args=(
                url, args.ingest_trees, args.per_request, done, out))
            timer = threading.Timer(args.mixed_seconds, stop.set)
            before = httpx.get(url + "/api/health").json()
            timer.start()
            writer.start()
            phase = read_clients(url, args.clients, ids, args.mixed_method, until=stop)
            done.set()
            writer.join()
            after = httpx.get(url + "/api/health").json()
            print(phase.row(f"similar by id, {args.mixed_method}, during the ingest "
                            f"({args.mixed_seconds:.0f} s)"))
            for e in phase.errors[:3]:
                print(f"  error: {e}")
            lat = np.array(out.get("latencies", [0.0]))
            print(f"\ningest through the API during the reads: {out.get('sent', 0)} trees sent "
                  f"in {len(lat)} requests of {args.per_request} files, {out.get('added', 0)} "
                  f"added, {out.get('failures', 0)} failed; request p50 "
                  f"{np.percentile(lat, 50):.2f} s, max {lat.max():.2f} s; tasks "
                  f"{before['tasks']} -> {after['tasks']}")
            for e in out.get("errors", [])[:3]:
                print(f"  ingest error: {e}")
            if out.get("sent", 0) < args.ingest_trees:
                print(f"(the ingest had not finished when the {args.mixed_seconds:.0f} s of "
                      "reads ended; it was stopped there)")
        metrics = httpx.get(url + "/api/metrics").json()
        print(f"\nserver's own view: index revisions {metrics['index_revision']}, "
              f"store revision {metrics['revision']}")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(f"machine speed after: {loop_seconds():.2f} s; load average "
          f"{os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
