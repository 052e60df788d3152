"""taskkb serve: the HTTP API against real knowledge bases (SQLite files, PostgreSQL when
available), in process (FastAPI's TestClient) and as real ``taskkb serve`` processes."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import tarfile
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from taskkb.kb import KnowledgeBase
from taskkb.server import ServerConfig, UploadLimits, create_app

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "corpus" / "train"
QUERY_FILE = ROOT / "corpus" / "test" / "cooking" / "c11_cut_apple.xml"
TOKEN = "s3cret-token-for-tests-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def tree_xml(n: int, action: str = "Pick") -> str:
    """A small BehaviorTree.CPP tree of its own for each ``n``."""
    return (f'<root BTCPP_format="4"><BehaviorTree ID="Gen{n}"><Sequence>'
            f'<Action ID="{action}Object{n}" name="grasp part {n}"/><Action ID="PlaceObject"/>'
            f"</Sequence></BehaviorTree></root>")


def cli_json(db: str, *args: str) -> object:
    """``taskkb --db DB ARGS`` in a subprocess; its JSON output."""
    proc = subprocess.run([sys.executable, "-m", "taskkb.cli", "--db", db, *args],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def corpus_db(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A SQLite knowledge base of the bundled training corpus (30 tasks)."""
    path = tmp_path_factory.mktemp("srv") / "kb.sqlite"
    with KnowledgeBase(path) as kb:
        kb.ingest([str(TRAIN)])
    return str(path)


@pytest.fixture(scope="module")
def client(corpus_db: str) -> Iterator[TestClient]:
    """A read-only client (no token configured: writes are refused)."""
    with TestClient(create_app(ServerConfig(db=corpus_db))) as c:
        yield c


@pytest.fixture
def writable(tmp_path: Path) -> Iterator[tuple[TestClient, str]]:
    """A client of a fresh knowledge base with a token, and the database path."""
    db = str(tmp_path / "w.sqlite")
    limits = UploadLimits(max_total=256 * 1024, max_file=64 * 1024, max_files=20,
                          max_unpacked=512 * 1024)
    with TestClient(create_app(ServerConfig(db=db, token=TOKEN, limits=limits)),
                    raise_server_exceptions=False) as c:
        yield c, db


# -- reads --------------------------------------------------------------------------------


def test_health_and_metrics(client: TestClient) -> None:
    health = client.get("/api/health").json()
    assert health["status"] == "ok" and health["tasks"] == 30 and health["revision"] >= 1
    client.post("/api/similar", json={"text": "pour water", "k": 2})
    client.get("/api/tasks/99999")
    m = client.get("/api/metrics").json()
    assert m["tasks"] == 30 and m["revision"] == health["revision"]
    assert m["db_bytes"] > 0
    assert m["index_revision"]["word"] == m["revision"]
    assert m["index_revision"]["lexical"] == m["revision"]
    sim = m["requests"]["POST /api/similar"]
    assert sim["count"] >= 1 and sim["p50_ms"] > 0 and sim["p99_ms"] >= sim["p50_ms"]
    assert m["requests"]["GET /api/tasks/{task_id}"]["errors"] >= 1


def test_similar_by_text_matches_the_cli(client: TestClient, corpus_db: str) -> None:
    text = "pick up the cup and pour water"
    got = client.post("/api/similar", json={"text": text, "k": 5}).json()
    cli = cli_json(corpus_db, "similar", "--text", text, "-k", "5", "--json")
    assert got["query"] == {"kind": "text", "text": text, "k": 5, "method": "hybrid",
                            "measure": "angular", "category": None, "explain": False,
                            "dense": "word"}
    assert [{k: v for k, v in r.items() if k not in ("tree_id", "source")}
            for r in got["results"]] == cli
    assert all(r["tree_id"] == r["tree"] and r["source"].endswith(".xml")
               for r in got["results"])


@pytest.mark.parametrize("options", [
    {"method": "hybrid"},
    {"method": "word", "measure": "magnitude"},
    {"method": "lexical", "category": "cooking"},
    {"method": "hybrid", "explain": True},
])
def test_similar_by_id_matches_the_cli(client: TestClient, corpus_db: str,
                                       options: dict) -> None:
    got = client.post("/api/similar", json={"id": 3, "k": 4, **options})
    assert got.status_code == 200
    args = ["similar", "--id", "3", "-k", "4", "--json", "--method", options["method"]]
    if "measure" in options:
        args += ["--measure", options["measure"]]
    if "category" in options:
        args += ["--category", options["category"]]
    if options.get("explain"):
        args.append("--explain")
    cli = cli_json(corpus_db, *args)
    rows = [{k: v for k, v in r.items() if k not in ("tree_id", "source")}
            for r in got.json()["results"]]
    assert rows == cli
    assert 3 not in [r["id"] for r in rows]


def test_similar_by_tree_text_and_upload_match_the_cli(client: TestClient,
                                                       corpus_db: str) -> None:
    xml = QUERY_FILE.read_text()
    cli = cli_json(corpus_db, "similar", str(QUERY_FILE), "-k", "5", "--json")
    by_text = client.post("/api/similar", json={"source": xml, "filename": "q.xml", "k": 5})
    by_upload = client.post("/api/similar/upload", files={"file": ("q.xml", xml.encode())},
                            data={"k": "5"})
    for got in (by_text, by_upload):
        assert got.status_code == 200, got.text
        assert got.json()["query"]["tree_id"] == "c11_cut_apple"
        assert [{k: v for k, v in r.items() if k not in ("tree_id", "source")}
                for r in got.json()["results"]] == cli


def test_tasks_list_show_and_source_match_the_cli(client: TestClient, corpus_db: str) -> None:
    listed = cli_json(corpus_db, "list", "--json")
    page = client.get("/api/tasks", params={"offset": 5, "limit": 7}).json()
    assert page["total"] == 30
    assert [{k: v for k, v in t.items() if k != "tree_id"} for t in page["tasks"]] == \
        listed[5:12]
    cooking = client.get("/api/tasks", params={"category": "cooking", "limit": 1000}).json()
    assert cooking["total"] == sum(1 for t in listed if t["category"] == "cooking") > 0
    found = client.get("/api/tasks", params={"q": "SALMON"}).json()
    assert found["total"] >= 1
    assert all("salmon" in t["tree_id"].lower() or "salmon" in t["source"].lower()
               for t in found["tasks"])
    shown = client.get("/api/tasks/4").json()
    cli = cli_json(corpus_db, "show", "4", "--json")
    assert shown["tree_id"] == cli["tree"]
    assert {k: v for k, v in shown.items() if k not in ("tree", "tree_id")} == \
        {k: v for k, v in cli.items() if k != "tree"}
    assert shown["tree"]["id"] == cli["tree"] and shown["tree"]["root"] == cli["root"]
    xml = client.get("/api/tasks/4/source")
    assert xml.headers["content-type"].startswith("text/xml")
    proc = subprocess.run([sys.executable, "-m", "taskkb.cli", "--db", corpus_db, "show", "4",
                           "--xml"], capture_output=True, text=True, check=True, timeout=300)
    assert xml.text == proc.stdout


def test_transfer_embed_compare_match_the_cli(client: TestClient, corpus_db: str,
                                              tmp_path: Path) -> None:
    new = tmp_path / "new.xml"
    new.write_text(tree_xml(1, "Grasp"))
    got = client.post("/api/transfer", json={
        "source": 1, "where": "1", "new": {"source": new.read_text(), "filename": "new.xml"},
        "k": 3}).json()
    cli = cli_json(corpus_db, "transfer", "id:1", "--replace", "1", "--with", str(new),
                   "-k", "3", "--json")
    assert {k: v for k, v in got.items() if k != "replaced"} == cli
    assert got["replaced"].startswith("<") and "GraspObject1" in got["replaced"]

    emb = client.post("/api/embed", json={"source": QUERY_FILE.read_text(),
                                          "filename": "q.xml"}).json()
    cli = cli_json(corpus_db, "embed", str(QUERY_FILE), "--json")
    assert {k: v for k, v in emb.items() if k != "tree_id"} == cli
    assert emb["tree_id"] == "c11_cut_apple" and emb["dim"] == len(emb["vector"])

    cmp_ids = client.post("/api/compare", json={"ids": [1, 2, 3]}).json()
    cli = cli_json(corpus_db, "compare", "id:1", "id:2", "id:3", "--json")
    assert {k: v for k, v in cmp_ids.items() if k not in ("ids", "matrix")} == cli
    assert cmp_ids["matrix"] == cli["angular"] and cmp_ids["ids"] == [1, 2, 3]
    cmp_src = client.post("/api/compare", json={"sources": [
        QUERY_FILE.read_text(), {"source": new.read_text(), "filename": "new.xml"}]}).json()
    cli = cli_json(corpus_db, "compare", str(QUERY_FILE), str(new), "--json")
    assert {k: v for k, v in cmp_src.items() if k not in ("ids", "matrix")} == cli


def test_map_is_a_deterministic_pca(client: TestClient) -> None:
    import numpy as np

    a = client.get("/api/map").json()
    assert len(a["points"]) == 30 and a == client.get("/api/map").json()
    assert {"id", "x", "y", "category", "tree_id"} <= set(a["points"][0])
    xs = np.array([[p["x"], p["y"]] for p in a["points"]])
    # Principal axes: centred, uncorrelated, the first with the larger variance.
    assert abs(xs.mean(axis=0)).max() < 1e-9
    assert abs(np.corrcoef(xs.T)[0, 1]) < 1e-6 and xs[:, 0].var() >= xs[:, 1].var()


# -- errors -------------------------------------------------------------------------------


def test_errors_are_one_json_line_with_the_right_status(client: TestClient) -> None:
    cases = [
        (client.post("/api/similar", json={"text": "a", "id": 1}), 400, "exactly one"),
        (client.post("/api/similar", json={"text": "pour", "k": 0}), 400, "k:"),
        (client.post("/api/similar", json={"text": "pour", "method": "nope"}), 400, "method"),
        (client.post("/api/similar", json={"text": "pour", "bogus": 1}), 400, "bogus"),
        (client.post("/api/similar", content=b"{not json",
                     headers={"content-type": "application/json"}), 400, ""),
        (client.post("/api/similar", json={"source": "<root><oops"}), 400, "<upload>"),
        (client.post("/api/similar", json={"id": 424242}), 404, "no task with id 424242"),
        (client.get("/api/tasks/424242"), 404, "424242"),
        (client.get("/api/tasks/424242/source"), 404, "424242"),
        (client.get("/api/tasks/abc"), 400, "task_id"),
        (client.get(f"/api/tasks/{2**64}"), 400, "task_id"),
        (client.post("/api/similar", json={"id": 2**64}), 400, "id"),
        (client.post("/api/transfer", json={"source": 2**64, "where": "0", "new": 1}), 400,
         "source"),
        (client.post("/api/transfer", json={"source": 424242, "where": "0", "new": 1}), 404,
         "424242"),
        (client.post("/api/compare", json={"ids": [1]}), 400, "at least two"),
        (client.get("/api/nothing-here"), 404, "no such endpoint"),
        (client.post("/api/similar", json={"text": "the and of"}), 400, "stop words"),
    ]
    for response, status, words in cases:
        assert response.status_code == status, (response.request.url, response.text)
        body = response.json()
        assert set(body) == {"error"} and words in body["error"], body
        assert "Traceback" not in body["error"] and "\n" not in body["error"]


def test_a_bug_is_a_generic_500_and_a_log_line(corpus_db: str,
                                               caplog: pytest.LogCaptureFixture) -> None:
    app = create_app(ServerConfig(db=corpus_db))

    def broken() -> None:
        raise ZeroDivisionError("secret detail")

    app.add_api_route("/api/broken", broken)
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/api/broken")
    assert r.status_code == 500
    assert r.json() == {"error": "internal server error (the details are in the server's log)"}
    assert "secret" not in r.text
    assert any("internal error on GET /api/broken" in rec.getMessage() for rec in caplog.records)


def test_writes_without_a_configured_token_are_403(client: TestClient) -> None:
    r = client.post("/api/ingest", files={"files": ("a.xml", tree_xml(1).encode())},
                    headers=AUTH)
    assert r.status_code == 403 and "--token" in r.json()["error"]
    assert client.delete("/api/tasks/1", headers=AUTH).status_code == 403
    assert client.get("/api/health").json()["tasks"] == 30


def test_writes_need_the_right_token(writable: tuple[TestClient, str]) -> None:
    c, _ = writable
    files = {"files": ("a.xml", tree_xml(1).encode())}
    assert c.post("/api/ingest", files=files).status_code == 401
    r = c.post("/api/ingest", files=files, headers={"Authorization": "Bearer wrong-token-xyz"})
    assert r.status_code == 401 and r.json() == {"error": "wrong token"}
    assert r.headers["www-authenticate"] == "Bearer"
    ok = c.post("/api/ingest", files=files, headers={"X-Taskkb-Token": TOKEN})
    assert ok.status_code == 200 and ok.json()["added"] == 1


def test_token_reads(corpus_db: str) -> None:
    app = create_app(ServerConfig(db=corpus_db, token=TOKEN, token_reads=True))
    with TestClient(app) as c:
        assert c.get("/api/tasks").status_code == 401
        assert c.post("/api/similar", json={"text": "pour water"}).status_code == 401
        assert c.get("/api/tasks", headers=AUTH).json()["total"] == 30
        assert c.get("/api/health").status_code == 200  # for load balancers


def test_a_short_token_or_token_reads_without_one_is_refused() -> None:
    from taskkb.errors import TaskKBError

    with pytest.raises(TaskKBError, match="at least 16"):
        create_app(ServerConfig(db="sqlite://", token="short", warm_up=False))
    with pytest.raises(TaskKBError, match="needs a token"):
        create_app(ServerConfig(db="sqlite://", token_reads=True, warm_up=False))


def test_cors_is_off_unless_an_origin_is_given(corpus_db: str, client: TestClient) -> None:
    origin = {"Origin": "http://elsewhere.example"}
    assert "access-control-allow-origin" not in client.get("/api/tasks", headers=origin).headers
    app = create_app(ServerConfig(db=corpus_db, cors_origins=("http://elsewhere.example",)))
    with TestClient(app) as c:
        got = c.get("/api/tasks", headers=origin).headers
        assert got["access-control-allow-origin"] == "http://elsewhere.example"
        other = c.get("/api/tasks", headers={"Origin": "http://evil.example"}).headers
        assert "access-control-allow-origin" not in other


def test_docs_are_served_offline(client: TestClient) -> None:
    page = client.get("/docs").text
    assert "/_swagger/swagger-ui-bundle.js" in page and "cdn" not in page.lower()
    assert client.get("/_swagger/swagger-ui-bundle.js").status_code == 200
    spec = client.get("/openapi.json").json()
    for path in ("/api/health", "/api/metrics", "/api/similar", "/api/similar/upload",
                 "/api/transfer", "/api/embed", "/api/compare", "/api/tasks",
                 "/api/tasks/{task_id}", "/api/tasks/{task_id}/source", "/api/ingest",
                 "/api/map"):
        assert path in spec["paths"], path
    assert "delete" in spec["paths"]["/api/tasks/{task_id}"]


# -- writes ---------------------------------------------------------------------------------


def test_ingest_files_then_remove(writable: tuple[TestClient, str]) -> None:
    c, db = writable
    files = [("files", (f"t{i}.xml", tree_xml(i).encode())) for i in range(3)]
    r = c.post("/api/ingest", files=files, data={"category": "gen", "tags": "a, b"},
               headers=AUTH).json()
    assert (r["added"], r["updated"], r["unchanged"], r["refused"]) == (3, 0, 0, [])
    assert (r["files"], r["stored"], r["duplicates"]) == (3, 3, 0)
    again = c.post("/api/ingest", files=files[:1], headers=AUTH).json()
    assert (again["added"], again["unchanged"]) == (0, 1)
    listed = cli_json(db, "list", "--json")
    assert sorted(t["source"] for t in listed) == ["t0.xml", "t1.xml", "t2.xml"]
    assert all(t["category"] == "gen" and t["tags"] == ["a", "b"] for t in listed)
    # The server's own next answer includes the write (its indexes caught up).
    hits = c.post("/api/similar", json={"text": "grasp part", "k": 5}).json()["results"]
    assert {h["id"] for h in hits} == {t["id"] for t in listed}
    gone = listed[0]["id"]
    assert c.delete(f"/api/tasks/{gone}").status_code == 401
    assert c.delete(f"/api/tasks/{gone}", headers=AUTH).json() == {"removed": True, "id": gone}
    assert c.delete(f"/api/tasks/{gone}", headers=AUTH).status_code == 404
    hits = c.post("/api/similar", json={"text": "grasp part", "k": 5}).json()["results"]
    assert gone not in {h["id"] for h in hits} and len(hits) == 2


def test_hostile_xml_is_refused_as_by_the_cli(writable: tuple[TestClient, str],
                                              tmp_path: Path) -> None:
    c, db = writable
    laughs = ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaaaaaaaa">'
              '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]><root>&b;</root>')
    external = ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
                '<root BTCPP_format="4"><BehaviorTree ID="X"><Action ID="&x;"/>'
                "</BehaviorTree></root>")
    got = c.post("/api/ingest", headers=AUTH, files=[
        ("files", ("laughs.xml", laughs.encode())), ("files", ("ext.xml", external.encode()))]
    ).json()
    assert got["added"] == 0 and [r["file"] for r in got["refused"]] == ["laughs.xml", "ext.xml"]
    for name, text in (("laughs.xml", laughs), ("ext.xml", external)):
        (tmp_path / name).write_text(text)
    cli = cli_json(str(tmp_path / "cli.sqlite"), "ingest", str(tmp_path / "laughs.xml"),
                   str(tmp_path / "ext.xml"), "--json")
    strip = [r["reason"].split(": ", 1)[1] for r in cli["rejected"]]
    assert [r["reason"].split(": ", 1)[1] for r in got["refused"]] == strip
    assert "passwd" not in json.dumps(cli_json(db, "list", "--json"))


def _tar(members: list[tarfile.TarInfo], data: dict[str, bytes], mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tar:
        for info in members:
            body = data.get(info.name)
            if body is not None:
                info.size = len(body)
            tar.addfile(info, io.BytesIO(body) if body is not None else None)
    return buf.getvalue()


def _member(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = link
    return info


def test_archives_are_ingested(writable: tuple[TestClient, str]) -> None:
    c, db = writable
    tgz = _tar([_member("lib/a.xml"), _member("lib/sub/b.xml"), _member("README.txt")],
               {"lib/a.xml": tree_xml(10).encode(), "lib/sub/b.xml": tree_xml(11).encode(),
                "README.txt": b"not a tree"})
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("z/c.xml", tree_xml(12))
    r = c.post("/api/ingest", headers=AUTH, files=[
        ("files", ("lib.tar.gz", tgz)), ("files", ("more.zip", zbuf.getvalue()))])
    assert r.status_code == 200, r.text
    r = r.json()
    assert r["added"] == 3 and r["refused"] == []
    assert sorted(t["source"] for t in cli_json(db, "list", "--json")) == [
        "lib.tar.gz:lib/a.xml", "lib.tar.gz:lib/sub/b.xml", "more.zip:z/c.xml"]


@pytest.mark.parametrize("member, why", [
    (_member("/etc/evil.xml"), "absolute path"),
    (_member("../evil.xml"), "'..'"),
    (_member("lib/../../evil.xml"), "'..'"),
    (_member("lib/link.xml", tarfile.SYMTYPE, "/etc/passwd"), "a link"),
    (_member("lib/hard.xml", tarfile.LNKTYPE, "lib/a.xml"), "a link"),
    (_member("lib/dev", tarfile.CHRTYPE), "a device"),
    (_member("lib/fifo", tarfile.FIFOTYPE), "a FIFO"),
])
def test_tar_escapes_are_refused(writable: tuple[TestClient, str], member: tarfile.TarInfo,
                                 why: str) -> None:
    c, db = writable
    data = {"lib/a.xml": tree_xml(1).encode()}
    if member.type == tarfile.REGTYPE:
        data[member.name] = tree_xml(2).encode()
    blob = _tar([_member("lib/a.xml"), member], data)
    r = c.post("/api/ingest", headers=AUTH, files={"files": ("lib.tgz", blob)})
    assert r.status_code == 400 and why in r.json()["error"], r.text
    assert "archive refused" in r.json()["error"]
    assert cli_json(db, "list", "--json") == []  # nothing of it stored


def test_zip_escapes_and_bombs_are_refused(writable: tuple[TestClient, str]) -> None:
    c, db = writable

    def zipped(*entries: tuple[zipfile.ZipInfo | str, bytes]) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for info, body in entries:
                zf.writestr(info, body)
        return buf.getvalue()

    link = zipfile.ZipInfo("lib/link.xml")
    link.external_attr = (0o120777 << 16)
    cases = [
        (zipped(("../up.xml", tree_xml(1).encode())), "'..'"),
        (zipped(("/abs.xml", tree_xml(1).encode())), "absolute"),
        (zipped(("C:/win.xml", tree_xml(1).encode())), "absolute"),
        (zipped((link, b"/etc/passwd")), "a link"),
        # 1 MiB of zeros compresses to 1 KiB: over the 64 KiB per-file limit once read.
        (zipped(("bomb.xml", b"\0" * (1 << 20))), "limit of one file"),
        # Many members within the per-file limit: over the 512 KiB unpacked in all.
        (zipped(*((f"m{i}.xml", b" " * 60_000) for i in range(12))), "more than"),
    ]
    for blob, why in cases:
        assert len(blob) < 256 * 1024
        r = c.post("/api/ingest", headers=AUTH, files={"files": ("lib.zip", blob)})
        assert r.status_code == 400 and why in r.json()["error"], r.text
    many = zipped(*((f"m{i}.xml", tree_xml(i).encode()) for i in range(21)))
    r = c.post("/api/ingest", headers=AUTH, files={"files": ("lib.zip", many)})
    assert r.status_code == 400 and "more than 20 members" in r.json()["error"]
    assert cli_json(db, "list", "--json") == []


def test_upload_limits_are_413(writable: tuple[TestClient, str]) -> None:
    c, db = writable
    big = b"<root>" + b" " * (70 * 1024) + b"</root>"
    r = c.post("/api/ingest", headers=AUTH, files={"files": ("big.xml", big)})
    assert r.status_code == 413 and "big.xml" in r.json()["error"]
    r = c.post("/api/ingest", headers=AUTH,
               files=[("files", (f"f{i}.xml", b"<root/>")) for i in range(21)])
    assert r.status_code == 413 and "more than 20 files" in r.json()["error"]
    huge = [("files", (f"h{i}.xml", b" " * 60_000)) for i in range(5)]
    r = c.post("/api/ingest", headers=AUTH, files=huge)
    assert r.status_code == 413 and "262,144-byte limit" in r.json()["error"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
        for _ in range(100):
            yield b"x" * 8192

    r = c.post("/api/ingest", headers={**AUTH, "content-type": "multipart/form-data; "
                                       "boundary=zz"}, content=chunks())
    assert r.status_code == 413
    r = c.post("/api/similar", content=json.dumps({"text": "x" * 300_000}),
               headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert cli_json(db, "list", "--json") == []


# -- real processes -----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """A ``taskkb serve`` subprocess on a free port."""

    def __init__(self, db: str, token: str | None = TOKEN, *extra: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "TASKKB_TOKEN": token or ""}
        self.log = open(os.devnull, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "taskkb.cli", "--db", db, "serve", "--port", str(self.port),
             "--no-access-log", *extra], env=env, stdout=self.log, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 120
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"taskkb serve exited: {self.proc.stderr.read().decode()}")
            try:
                if httpx.get(self.url + "/api/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise AssertionError("taskkb serve did not answer within 120 s")
            time.sleep(0.2)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)
        self.log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        self.log.close()


def test_a_real_server_answers_as_the_cli(corpus_db: str) -> None:
    server = Server(corpus_db, None)
    try:
        got = httpx.post(server.url + "/api/similar", json={"id": 5, "k": 5}, timeout=60)
        cli = cli_json(corpus_db, "similar", "--id", "5", "-k", "5", "--json")
        assert [{k: v for k, v in r.items() if k not in ("tree_id", "source")}
                for r in got.json()["results"]] == cli
        refused = httpx.post(server.url + "/api/ingest", headers=AUTH, timeout=60,
                             files={"files": ("a.xml", tree_xml(1).encode())})
        assert refused.status_code == 403
        assert httpx.get(server.url + "/").status_code == 200
    finally:
        server.stop()


def test_several_worker_processes_share_the_port_and_the_store(corpus_db: str) -> None:
    """`taskkb serve --workers 2`: two processes answer on the one port (seen by the pid in
    /api/health, over fresh connections), and a tree ingested through one of them is in
    every later answer, whichever process gives it."""
    server = Server(corpus_db, TOKEN, "--workers", "2")
    try:
        seen: set[int] = set()
        for _ in range(200):
            seen.add(httpx.get(server.url + "/api/health", timeout=30).json()["process"])
            if len(seen) == 2:
                break
        assert len(seen) == 2, "a second worker process never answered"
        r = httpx.post(server.url + "/api/ingest", headers=AUTH, timeout=60,
                       files={"files": ("gen700.xml", tree_xml(700).encode())}).json()
        assert r["added"] == 1
        query = {"text": "grasp part seven hundred", "k": 3, "method": "lexical"}
        answered: set[int] = set()
        for _ in range(40):
            health = httpx.get(server.url + "/api/health", timeout=30).json()
            assert health["revision"] == r["revision"]
            answered.add(health["process"])
            got = httpx.post(server.url + "/api/similar", json=query, timeout=60).json()
            assert got["results"][0]["tree"] == "Gen700"
        assert answered <= seen
    finally:
        server.stop()


def test_two_servers_over_one_postgresql_see_each_other(pg_database_url: str) -> None:
    with KnowledgeBase(pg_database_url) as kb:
        kb.ingest([str(TRAIN)])
    a, b = Server(pg_database_url), Server(pg_database_url)
    try:
        query = {"text": "grasp part seven hundred", "k": 3, "method": "lexical"}
        before = httpx.post(b.url + "/api/similar", json=query, timeout=60).json()["results"]
        assert all(r["tree"] != "Gen700" for r in before)
        r = httpx.post(a.url + "/api/ingest", headers=AUTH, timeout=60,
                       files={"files": ("gen700.xml", tree_xml(700).encode())}).json()
        assert r["added"] == 1
        for method in ("lexical", "hybrid", "word"):
            after = httpx.post(b.url + "/api/similar", json={**query, "method": method},
                               timeout=60).json()["results"]
            assert after[0]["tree"] == "Gen700", (method, after)
        new_id = after[0]["id"]
        assert httpx.get(f"{b.url}/api/tasks/{new_id}", timeout=60).json()["tree_id"] == "Gen700"
        assert httpx.delete(f"{b.url}/api/tasks/{new_id}", headers=AUTH, timeout=60).json() == \
            {"removed": True, "id": new_id}
        again = httpx.post(a.url + "/api/similar", json=query, timeout=60).json()["results"]
        assert new_id not in [x["id"] for x in again]
        health = [httpx.get(s.url + "/api/health", timeout=60).json() for s in (a, b)]
        assert health[0].pop("process") != health[1].pop("process")  # two processes
        assert health[0] == health[1] and health[0]["tasks"] == 30
    finally:
        a.stop()
        b.stop()


@pytest.mark.slow
def test_kill_9_during_uploads_loses_no_acknowledged_upload(tmp_path: Path) -> None:
    db = str(tmp_path / "crash.sqlite")
    server = Server(db)
    acked: list[int] = []
    lock = threading.Lock()
    stop = threading.Event()
    counter = iter(range(10**6))

    def upload() -> None:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            while not stop.is_set():
                with lock:
                    n = next(counter)
                try:
                    r = http.post("/api/ingest", headers=AUTH,
                                  files={"files": (f"u{n}.xml", tree_xml(n).encode())})
                except httpx.HTTPError:
                    return  # the server is gone
                if r.status_code == 200 and r.json()["added"] == 1:
                    with lock:
                        acked.append(n)

    threads = [threading.Thread(target=upload) for _ in range(6)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 120
    while len(acked) < 40 and time.monotonic() < deadline:
        time.sleep(0.05)
    server.kill()  # mid-way: uploads are in flight
    stop.set()
    for t in threads:
        t.join(60)
    assert len(acked) >= 40
    sent = next(counter)
    server = Server(db)
    try:
        tasks = httpx.get(server.url + "/api/tasks", params={"limit": 1000}, timeout=60).json()
    finally:
        server.stop()
    sources = [t["source"] for t in tasks["tasks"]]
    assert len(sources) == len(set(sources)), "an upload was stored twice"
    stored = {int(s[1:-4]) for s in sources}
    assert set(acked) <= stored, f"acknowledged but lost: {sorted(set(acked) - stored)}"
    assert stored <= set(range(sent))
    trees = {t["tree_id"] for t in tasks["tasks"]}
    assert trees == {f"Gen{n}" for n in stored}


def test_concurrent_reads_during_writes_all_succeed(writable: tuple[TestClient, str]) -> None:
    """Queries from several threads while another thread ingests and removes: every
    request answers 200, and the last answer reflects every write."""
    c, _ = writable
    c.post("/api/ingest", headers=AUTH, files={"files": ("seed.xml", tree_xml(0).encode())})
    statuses: list[int] = []
    lock = threading.Lock()
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            for body in ({"text": "grasp part", "k": 5}, {"id": 1, "k": 3, "method": "word"},
                         {"text": "place object", "method": "lexical"}):
                r = c.post("/api/similar", json=body)
                with lock:
                    statuses.append(r.status_code)

    readers = [threading.Thread(target=read) for _ in range(4)]
    for t in readers:
        t.start()
    try:
        for n in range(1, 25):
            r = c.post("/api/ingest", headers=AUTH,
                       files={"files": (f"c{n}.xml", tree_xml(n).encode())})
            assert r.status_code == 200 and r.json()["added"] == 1
            if n % 6 == 0:
                victim = c.get("/api/tasks", params={"q": f"c{n - 1}.xml"}).json()["tasks"][0]
                assert c.delete(f"/api/tasks/{victim['id']}", headers=AUTH).status_code == 200
    finally:
        done.set()
        for t in readers:
            t.join(60)
    assert statuses and set(statuses) == {200}
    listed = c.get("/api/tasks", params={"limit": 1000}).json()
    assert listed["total"] == 25 - 4
    hits = c.post("/api/similar", json={"text": "grasp part", "k": 50,
                                        "method": "lexical"}).json()["results"]
    assert {h["id"] for h in hits} == {t["id"] for t in listed["tasks"]}


# -- what runs on the event loop ------------------------------------------------------------


def test_only_small_plain_queries_run_on_the_event_loop() -> None:
    from taskkb.server.app import INLINE_MAX_K, SimilarBody, runs_inline

    assert runs_inline(SimilarBody(id=1))
    assert runs_inline(SimilarBody(text="pick up the cup", method="word", k=INLINE_MAX_K))
    assert not runs_inline(SimilarBody(id=1, k=INLINE_MAX_K + 1))
    assert not runs_inline(SimilarBody(id=1, explain=True))
    assert not runs_inline(SimilarBody(text="pick up the cup", method="sentence"))
    assert not runs_inline(SimilarBody(id=1, method="hybrid", dense="sentence"))


def test_the_event_loop_never_waits_behind_a_waiting_writer(corpus_db: str) -> None:
    """A catch-up waiting for the index lock waits for every slow read in the thread pool;
    ``read_if_current`` (the event loop's) steps aside then instead of waiting too."""
    from taskkb.server.served import RWLock, ServedKB

    gate = RWLock()
    with gate.try_shared() as got:
        assert got
    slow_read, writer_waits, writer_done = threading.Event(), threading.Event(), threading.Event()

    def reader() -> None:
        with gate.shared():
            slow_read.set()
            writer_waits.wait(10)
            time.sleep(0.2)  # the slow read goes on while the writer waits

    def writer() -> None:
        slow_read.wait(10)
        writer_waits.set()
        with gate.exclusive():
            pass
        writer_done.set()

    threads = [threading.Thread(target=reader), threading.Thread(target=writer)]
    for t in threads:
        t.start()
    writer_waits.wait(10)
    time.sleep(0.05)
    with gate.try_shared() as got:
        assert not got and not writer_done.is_set()
    for t in threads:
        t.join(10)
    with gate.try_shared() as got:
        assert got

    served = ServedKB(corpus_db)
    try:
        served.warm_up(("word",), lexical=False)
        calls: list[int] = []
        assert served.read_if_current(lambda kb: calls.append(1) or 1, dense=["word"]) == (True, 1)
        served._gate._waiting += 1  # a writer waiting for the lock
        try:
            assert served.read_if_current(lambda kb: calls.append(2), dense=["word"]) == \
                (False, None)
        finally:
            served._gate._waiting -= 1
        assert calls == [1]
    finally:
        served.close()


def test_warm_up_checks_the_lexical_kernel(corpus_db: str,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """A server imports and checks the lexical kernel while it warms up, so that no
    request pays for SciPy's import."""
    from taskkb.lexical import kernel
    from taskkb.server.served import ServedKB

    monkeypatch.setattr(kernel, "_checked", False)
    monkeypatch.setattr(kernel, "_adder", None)
    served = ServedKB(corpus_db)
    try:
        served.warm_up(("word",), lexical=True)
        assert kernel._checked
    finally:
        served.close()
