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

Every row also gives the **server's CPU per request**: user + system seconds of the server's
processes (the uvicorn process and its workers, from ``/proc/PID/stat``) over the phase,
divided by its requests. On a shared, loaded machine that is steadier than the latencies,
which count every wait; the clients' own CPU (this process) is not in it.

``--variant NAME[:http=h11|httptools,loop=asyncio|uvloop,src=DIR,workers=N]`` (repeatable)
runs phase 1 against one server per variant, all at once, each client asking them in turn
(A B A B ..., the same query to each), ``--rounds`` times: ``http``/``loop`` are uvicorn's
options, ``workers`` the variant's ``--workers``, ``src`` a checkout whose ``taskkb`` the
server imports (``PYTHONPATH``), to compare two versions of the server in one run. Without
``--variant``, one ``taskkb serve`` as a user starts it.

``--wrk SECONDS``: phase 1's by-id reads once more with ``wrk`` (a C load generator, Debian's
package; skipped when it is not on ``PATH``), 1 and ``--clients`` connections (on up to 2
threads), for that long per method, ids drawn from 1 to the largest stored id
(``bench/similar_by_id.lua``; an id that is not stored counts as failed): what the server
does when the clients' Python does not share the 2 cores with it.

``--series ROUNDS``: instead of the phases above, one-connection ``wrk`` reads (by id, each
method, ``--series-seconds`` each) ``ROUNDS`` times, the machine's speed
(``bench/machine_speed.py``) measured before each round: how the latency of one client
follows the load the machine's other tenants put on it.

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
    server_cpu: float | None = None  # CPU seconds of the server's processes over the phase

    def row(self, name: str) -> str:
        lat = np.array(self.latencies) * 1000
        p50, p99 = (np.percentile(lat, [50, 99]) if len(lat) else (float("nan"),) * 2)
        rate = len(lat) / self.seconds if self.seconds else 0.0
        done = len(lat) + self.failures
        cpu = (f"{self.server_cpu / done * 1000:.2f}" if self.server_cpu is not None and done
               else "-")
        return (f"| {name} | {len(lat)} | {p50:.2f} | {p99:.2f} | {rate:.0f} | "
                f"{self.failures} | {cpu} |")


HEADER = ("| what | requests | p50 ms | p99 ms | req/s | failed | server CPU ms/req |\n"
          "|---|---|---|---|---|---|---|")
CLOCK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()  # fields from the 3rd on (state, ppid, ...)


def server_cpu(root: int) -> float:
    """User + system CPU seconds of process ``root`` and its living descendants."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = _stat(int(entry.name))
            if fields is not None:
                parents[int(entry.name)] = int(fields[1])
    family = {root}
    grown = True
    while grown:
        more = {pid for pid, ppid in parents.items() if ppid in family} - family
        family |= more
        grown = bool(more)
    total = 0
    for pid in family:
        fields = _stat(pid)
        if fields is not None:
            total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15)
    return total / CLOCK


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


VARIANT_SERVER = """
import dataclasses, json, os, sys
import uvicorn
from taskkb.server import CONFIG_ENV, ServerConfig, create_app
db, port, workers, http, loop = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), *sys.argv[4:6]
config = ServerConfig(db=db, token=os.environ["TASKKB_TOKEN"])
common = dict(host="127.0.0.1", port=port, log_level="warning", access_log=False,
              http=http, loop=loop)
if workers <= 1:
    uvicorn.run(create_app(config), **common)
else:
    os.environ[CONFIG_ENV] = json.dumps(dataclasses.asdict(config))
    uvicorn.run("taskkb.server:app_from_environment", factory=True, workers=workers, **common)
"""


def parse_variant(spec: str) -> tuple[str, dict[str, str]]:
    """``NAME[:key=value,...]`` (keys: http, loop, src, workers)."""
    name, _, rest = spec.partition(":")
    opts = dict(kv.split("=", 1) for kv in rest.split(",") if kv)
    unknown = set(opts) - {"http", "loop", "src", "workers"}
    if unknown:
        raise SystemExit(f"--variant {spec}: unknown key(s) {', '.join(sorted(unknown))}")
    return name, opts


def start_server(db: str, workers: int = 1, variant: dict[str, str] | None = None
                 ) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "TASKKB_TOKEN": TOKEN, "TASKKB_LOG_LEVEL": "WARNING"}
    if variant:
        if "src" in variant:
            env["PYTHONPATH"] = os.pathsep.join(
                [variant["src"], *filter(None, [os.environ.get("PYTHONPATH")])])
        cmd = [sys.executable, "-c", VARIANT_SERVER, db, str(port),
               variant.get("workers", str(workers)),
               variant.get("http", "auto"), variant.get("loop", "auto")]
    else:
        cmd = [sys.executable, "-m", "taskkb.cli", "--db", db, "serve", "--port", str(port),
               "--no-access-log", "--log-level", "warning", "--workers", str(workers)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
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
                 path: str = "/api/similar", server: int | None = None) -> Phase:
    """``clients`` threads asking until ``total`` requests are done or ``until`` is set;
    with ``server`` (its pid), the CPU its processes used meanwhile."""
    phase = Phase()
    cpu0 = server_cpu(server) if server is not None else None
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
    if server is not None and cpu0 is not None:
        phase.server_cpu = server_cpu(server) - cpu0
    return phase


def paired_clients(urls: list[str], pids: list[int], clients: int, ids: list[int],
                   method: str, total: int, path: str = "/api/similar") -> list[Phase]:
    """Like :func:`read_clients` over several servers at once: each client sends its
    requests to them in turn (A B A B ...), so that every server runs under the same load
    of the machine; one phase per server, with its processes' CPU over the whole run."""
    phases = [Phase() for _ in urls]
    cpu0 = [server_cpu(pid) for pid in pids]
    lock = threading.Lock()
    counter = iter(range(10**9))

    def work(seed: int) -> None:
        rng = random.Random(seed)
        mine: list[list[float]] = [[] for _ in urls]
        failures = [0] * len(urls)
        https = [httpx.Client(base_url=u, timeout=60) for u in urls]
        try:
            while True:
                with lock:
                    n = next(counter)
                if n >= total * len(urls):
                    break
                body = {"id": rng.choice(ids), "k": 10, "method": method}
                for i, http in enumerate(https):  # the same query to each, in turn
                    t0 = time.perf_counter()
                    try:
                        r = (http.post(path, json=body) if path == "/api/similar"
                             else http.get(path))
                        ok = r.status_code == 200
                    except httpx.HTTPError:
                        ok = False
                    if ok:
                        mine[i].append(time.perf_counter() - t0)
                    else:
                        failures[i] += 1
                with lock:  # each turn asked every server once: count it for all
                    for _ in urls[1:]:
                        next(counter)
        finally:
            for http in https:
                http.close()
        with lock:
            for i, phase in enumerate(phases):
                phase.latencies.extend(mine[i])
                phase.failures += failures[i]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - t0
    for phase, pid, before in zip(phases, pids, cpu0, strict=True):
        phase.seconds = seconds
        phase.server_cpu = server_cpu(pid) - before
    return phases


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
    """``KnowledgeBase.similar(id)`` timed in this process, per method (the last column:
    this process's CPU per query)."""
    from taskkb.kb import KnowledgeBase

    rows = []
    with KnowledgeBase(db) as kb:
        for method in methods:
            kb.similar(ids[0], 10, method=method)  # load the indexes
            took = []
            cpu0 = time.process_time()
            for task_id in ids[:n]:
                t0 = time.perf_counter()
                kb.similar(task_id, 10, method=method)
                took.append(time.perf_counter() - t0)
            cpu = (time.process_time() - cpu0) / len(took) * 1000
            lat = np.array(took) * 1000
            rows.append(f"| KnowledgeBase.similar, {method} | {len(lat)} | "
                        f"{np.percentile(lat, 50):.2f} | {np.percentile(lat, 99):.2f} | "
                        f"{len(lat) / sum(took):.0f} | 0 | {cpu:.2f} |")
    return rows


def stored_ids(url: str) -> list[int]:
    """Ids to ask for: the first 1,000 and 20 random pages of 1,000 (seeded)."""
    total = httpx.get(url + "/api/tasks", params={"limit": 1}).json()["total"]
    listing = httpx.get(url + "/api/tasks", params={"limit": 1000, "offset": 0}).json()
    rng = random.Random(0)
    ids = [t["id"] for t in listing["tasks"]]
    for offset in rng.sample(range(0, max(total - 1000, 1)), 20):
        page = httpx.get(url + "/api/tasks", params={"limit": 1000, "offset": offset})
        ids.extend(t["id"] for t in page.json()["tasks"])
    ids = sorted(set(ids))
    print(f"{total} tasks; querying {len(ids)} distinct ids at random\n")
    return ids


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def reads(url: str, pid: int, args: argparse.Namespace, ids: list[int], methods: list[str],
          label: str = "") -> None:
    """Phase 1: health, then similar by id per method (8 clients), then per method with one
    client."""
    tag = f"{label}: " if label else ""
    read_clients(url, args.clients, ids, "hybrid", total=200, path="/api/health")
    print(read_clients(url, args.clients, ids, "hybrid", total=args.requests,
                       path="/api/health", server=pid).row(f"{tag}GET /api/health"),
          flush=True)
    for method in methods:
        read_clients(url, args.clients, ids, method, total=100)  # warm
        phase = read_clients(url, args.clients, ids, method, total=args.requests, server=pid)
        print(phase.row(f"{tag}POST /api/similar by id, {method}, {args.clients} clients"),
              flush=True)
        for e in phase.errors[:3]:
            print(f"  error: {e}")
    for method in methods:
        single = read_clients(url, 1, ids, method, total=min(500, args.requests), server=pid)
        print(single.row(f"{tag}POST /api/similar by id, {method}, 1 client"), flush=True)


def wrk_phase(url: str, pid: int, clients: int, method: str, seconds: float,
              max_id: int) -> str | None:
    """By-id reads from ``wrk`` (see the module doc): a table row, or None without wrk."""
    import re
    import shutil

    exe = shutil.which("wrk")
    if exe is None:
        return None
    script = Path(__file__).with_name("similar_by_id.lua")
    cpu0 = server_cpu(pid)
    out = subprocess.run([exe, "-t", str(min(2, clients)), "-c", str(clients),
                          "-d", f"{seconds:g}s", "--latency", "-s", str(script), url,
                          "--", str(max_id), method],
                         capture_output=True, text=True, check=True).stdout
    cpu = server_cpu(pid) - cpu0

    def ms(label: str) -> float:
        m = re.search(rf"^\s*{label}%\s+([\d.]+)(us|ms|s)\b", out, re.MULTILINE)
        if m is None:
            return float("nan")
        return float(m.group(1)) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[m.group(2)]

    done = int(re.search(r"(\d+) requests in", out).group(1))  # type: ignore[union-attr]
    bad = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    errors = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), "
                       r"timeout (\d+)", out)
    failed = (int(bad.group(1)) if bad else 0) + (
        sum(int(g) for g in errors.groups()) if errors else 0)
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    per = f"{cpu / done * 1000:.2f}" if done else "-"
    return (f"| POST /api/similar by id, {method}, {clients} connections (wrk) | {done} | "
            f"{ms('50'):.2f} | {ms('99'):.2f} | {rate:.0f} | {failed} | {per} |")


def series(url: str, pid: int, args: argparse.Namespace, methods: list[str],
           max_id: int) -> None:
    """``--series``: rounds of one-connection reads per method, each after the machine's
    speed."""
    for method in methods:  # warm
        if wrk_phase(url, pid, 1, method, 2, max_id) is None:
            print("(wrk is not on PATH: --series needs it)")
            return
    print("| round | machine loop s | " + HEADER.split("\n")[0].lstrip("| "))
    print("|---|---|---|---|---|---|---|---|---|")
    for n in range(1, args.series + 1):
        loop = loop_seconds()
        for method in methods:
            row = wrk_phase(url, pid, 1, method, args.series_seconds, max_id)
            print(f"| {n} | {loop:.2f} {row}", flush=True)


def variants(args: argparse.Namespace, methods: list[str]) -> None:
    """Phase 1 against every ``--variant`` at once, requests alternated between them, for
    ``--rounds`` rounds (req/s there is each server's share of the run)."""
    specs = [parse_variant(v) for v in args.variant]
    servers = []
    try:
        for _, opts in specs:
            servers.append(start_server(args.db, args.workers, opts))
        urls = [url for _, url in servers]
        pids = [proc.pid for proc, _ in servers]
        ids = stored_ids(urls[0])
        print(HEADER)
        for round_no in range(args.rounds):
            runs = [("GET /api/health", "/api/health", "hybrid", args.clients)]
            runs += [(f"POST /api/similar by id, {m}, {args.clients} clients", "/api/similar",
                      m, args.clients) for m in methods]
            runs.append((f"POST /api/similar by id, {args.mixed_method}, 1 client",
                         "/api/similar", args.mixed_method, 1))
            for what, path, method, clients in runs:
                paired_clients(urls, pids, clients, ids, method, 50, path)  # warm
                phases = paired_clients(urls, pids, clients, ids, method, args.requests, path)
                for (name, _), phase in zip(specs, phases, strict=True):
                    print(phase.row(f"{name} (round {round_no + 1}): {what}"), flush=True)
    finally:
        for proc, _ in servers:
            stop_server(proc)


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
    ap.add_argument("--variant", action="append", default=[],
                    metavar="NAME[:http=..,loop=..,src=DIR,workers=N]",
                    help="phase 1 only, once per variant and round (see the module doc)")
    ap.add_argument("--rounds", type=int, default=2, help="with --variant: A B A B ...")
    ap.add_argument("--series", type=int, default=0, metavar="ROUNDS",
                    help="only one-connection wrk reads, ROUNDS times (see the module doc)")
    ap.add_argument("--series-seconds", type=float, default=8.0)
    ap.add_argument("--wrk", type=float, default=0.0, metavar="SECONDS",
                    help="by-id reads from wrk too, this long per method and client count")
    args = ap.parse_args()
    methods = args.methods.split(",")

    print(f"# bench_server ({code_state()}), {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}")
    print(f"machine speed before: {loop_seconds():.2f} s (bench/machine_speed.py loop)")
    if args.variant:
        variants(args, methods)
        print(f"machine speed after: {loop_seconds():.2f} s; load average "
              f"{os.getloadavg()[0]:.2f}")
        return 0
    proc, url = start_server(args.db, args.workers)
    try:
        ids = stored_ids(url)
        if args.series:
            series(url, proc.pid, args, methods, max(ids))
            return 0
        print(HEADER)
        reads(url, proc.pid, args, ids, methods)
        if args.wrk > 0:
            for method in methods:
                for clients in sorted({1, args.clients}):
                    row = wrk_phase(url, proc.pid, clients, method, args.wrk, max(ids))
                    if row is None:
                        print("(wrk is not on PATH: its phase skipped)")
                        break
                    print(row, flush=True)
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
            phase = read_clients(url, args.clients, ids, args.mixed_method, until=stop,
                                 server=proc.pid)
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
        stop_server(proc)
    print(f"machine speed after: {loop_seconds():.2f} s; load average "
          f"{os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
