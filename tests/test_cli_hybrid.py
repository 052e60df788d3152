"""`taskkb similar --method hybrid|lexical` and `taskkb index check|rebuild --method lexical`
as a user runs them: a real process, its stdout, its stderr and its exit status."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from taskkb.errors import TaskKBError
from taskkb.kb import KnowledgeBase

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "corpus"


def taskkb(db: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from taskkb.cli import main; main()", "--db", str(db), *args],
        capture_output=True, text=True, timeout=300, check=False, cwd=ROOT,
    )


def ok(db: Path, *args: str) -> subprocess.CompletedProcess[str]:
    proc = taskkb(db, *args)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli_hybrid") / "kb.sqlite"
    ok(path, "ingest", str(CORPUS / "train"))
    return path


def test_similar_hybrid_json(db: Path) -> None:
    out = json.loads(ok(db, "similar", "--text", "weld the seam of the plates", "--method",
                        "hybrid", "-k", "5", "--json").stdout)
    assert len(out) == 5 and [r["rank"] for r in out] == [1, 2, 3, 4, 5]
    scores = [r["score"] for r in out]
    assert scores == sorted(scores, reverse=True)
    assert all(r["magnitude"] is not None and "explain" not in r for r in out)
    assert out[0]["category"] == "welding"
    with KnowledgeBase(db) as kb:  # the CLI gives what the API gives
        api = kb.similar("weld the seam of the plates", k=5, method="hybrid")
    assert [r["id"] for r in out] == [r.id for r in api]
    assert scores == pytest.approx([r.score for r in api])
    by_id = json.loads(ok(db, "similar", "--id", str(out[0]["id"]), "--method", "hybrid",
                          "--json").stdout)
    assert by_id and out[0]["id"] not in [r["id"] for r in by_id]
    query_file = sorted((CORPUS / "test" / "welding").glob("*.xml"))[0]
    lexical = json.loads(ok(db, "similar", str(query_file), "--method", "lexical",
                            "--json").stdout)
    assert lexical and all(r["magnitude"] is None for r in lexical)


def test_similar_explain_prints_signals(db: Path) -> None:
    text = ok(db, "similar", "--text", "pour water into the cup", "--method", "hybrid",
              "-k", "3", "--explain").stdout
    for name in ("lexical", "word", "hybrid"):
        assert text.count(f"   {name} ") == 3, text
    assert "terms" in text and "actions" in text
    data = json.loads(ok(db, "similar", "--text", "pour water into the cup", "--method",
                         "hybrid", "-k", "3", "--explain", "--json").stdout)
    for r in data:
        signals = r["explain"]["signals"]
        assert set(signals) == {"lexical", "word", "hybrid"}
        assert signals["hybrid"]["rank"] == r["rank"]
        assert signals["hybrid"]["score"] == pytest.approx(r["score"], abs=1e-5)
        assert isinstance(r["explain"]["shared_terms"], list)


BAD_TEXTS = {
    "empty": "",
    "blank": "   ",
    "stop words": "the and of it",
    "too long": "weld " * 4_000,  # 20,000 characters
    "nothing known": "焊接钢板然后检查焊缝",  # CJK: no stored task has it
}


@pytest.mark.parametrize("method", ["hybrid", "lexical"])
@pytest.mark.parametrize("case", sorted(BAD_TEXTS))
def test_bad_text_is_one_error_line(db: Path, case: str, method: str) -> None:
    text = BAD_TEXTS[case]
    assert case != "too long" or len(text) == 20_000
    proc = taskkb(db, "similar", "--text", text, "--method", method)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("Error:"), proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_unknown_method_is_one_error_line(db: Path) -> None:
    proc = taskkb(db, "similar", "--text", "weld the seam", "--method", "bm25")
    lines = proc.stderr.splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and lines[0].startswith("Error:")
    assert "bm25" in lines[0] and "hybrid" in lines[0]


def test_index_check_lexical(tmp_path: Path) -> None:
    db = tmp_path / "kb.sqlite"
    ok(db, "ingest", str(CORPUS / "train" / "welding"))
    ok(db, "similar", "--text", "weld the seam", "--method", "lexical")
    report = json.loads(ok(db, "index", "check", "--method", "lexical", "--json").stdout)
    assert report["status"] == "ok" and report["tasks_in_index"] == report["tasks_in_db"] > 0
    path = Path(report["path"])
    assert path.is_file()
    # an ingest catches an existing lexical index up itself
    ok(db, "ingest", str(CORPUS / "train" / "cooking"))
    assert taskkb(db, "index", "check", "--method", "lexical").returncode == 0
    # a removal does not: behind, exit 1; the next query catches it up
    ok(db, "remove", str(report["tasks_in_db"]))
    behind = taskkb(db, "index", "check", "--method", "lexical", "--json")
    assert behind.returncode == 1 and json.loads(behind.stdout)["status"] != "ok"
    ok(db, "similar", "--text", "slice the salmon", "--method", "hybrid")
    assert taskkb(db, "index", "check", "--method", "lexical").returncode == 0
    path.unlink()
    missing = taskkb(db, "index", "check", "--method", "lexical")
    assert missing.returncode == 1 and "missing" in missing.stdout
    rebuilt = ok(db, "index", "rebuild", "--method", "lexical")
    assert "lexical index rebuilt" in rebuilt.stdout and path.is_file()
    assert taskkb(db, "index", "check", "--method", "lexical").returncode == 0
    path.write_bytes(b"garbage")
    broken = taskkb(db, "index", "check", "--method", "lexical")
    assert broken.returncode == 1 and "unreadable" in broken.stdout
    ok(db, "similar", "--text", "slice the salmon", "--method", "lexical")
    assert taskkb(db, "index", "check", "--method", "lexical").returncode == 0


def test_the_cli_default_method_is_the_knowledge_bases() -> None:
    """The CLI spells the default out (it does not import the knowledge base to start fast);
    the two must agree."""
    from taskkb import cli, kb

    assert cli.DEFAULT_SEARCH == kb.DEFAULT_SEARCH


def test_text_from_standard_input(db: Path) -> None:
    """`--text -` reads the query from standard input: the same answers as `--text TEXT`;
    a 1 MB text (more than a command line can carry) is one line and exit 1."""
    base = [sys.executable, "-c", "from taskkb.cli import main; main()", "--db", str(db),
            "similar", "--json", "-k", "4", "--text"]
    text = "weld the seam of the plates"
    piped = subprocess.run([*base, "-"], input=text, capture_output=True, text=True,
                           timeout=300, check=False, cwd=ROOT)
    assert piped.returncode == 0, piped.stderr
    given = json.loads(ok(db, "similar", "--json", "-k", "4", "--text", text).stdout)
    assert json.loads(piped.stdout) == given
    for size, said in ((210_000, "bytes"), (4_000, "10,000")):  # 1 MB; 20,000 characters
        huge = subprocess.run([*base, "-"], input="weld " * size, capture_output=True,
                              text=True, timeout=300, check=False, cwd=ROOT)
        assert huge.returncode == 1 and huge.stdout == ""
        lines = huge.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error:") and said in lines[0], lines
    bad = subprocess.run([*base, "-"], input=b"pick cup \xff" + b"x" * 2_000_000,
                         capture_output=True, timeout=300, check=False, cwd=ROOT)
    assert bad.returncode == 1 and bad.stdout == b""  # refused, not cut at the bad byte


def test_id_queries_use_the_dense_method_asked_for(tmp_path: Path) -> None:
    """`--dense` is honoured by `similar --id`: the read-only fast path answers only for
    word, so on a knowledge base without typed vectors `--dense typed` says so (as the API
    does) instead of answering with word."""
    db = tmp_path / "kb.sqlite"
    with KnowledgeBase(db) as kb:
        kb.ingest([str(CORPUS / "train")])  # word vectors only
        want = [(r.id, round(r.score, 6)) for r in kb.similar(1, k=5, dense="word")]
        with pytest.raises(TaskKBError):
            kb.similar(1, k=5, dense="typed")
    got = json.loads(ok(db, "similar", "--id", "1", "-k", "5", "--json").stdout)
    assert [(r["id"], round(r["score"], 6)) for r in got] == want
    typed = taskkb(db, "similar", "--id", "1", "-k", "5", "--dense", "typed")
    assert typed.returncode == 1 and typed.stdout == ""
    assert typed.stderr.startswith("Error:") and "typed" in typed.stderr
