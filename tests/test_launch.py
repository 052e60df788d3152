"""The console script answers `similar --id` without click exactly as the click CLI does,
and hands every other command line to the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from taskkb.kb import KnowledgeBase
from taskkb.launch import QuickQuestion, quick_question

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("args", "expected"), [
    (["similar", "--id", "3"], QuickQuestion("env.sqlite", 3, 10, "hybrid", "angular", False)),
    (["--db", "a.sqlite", "similar", "--id", "7", "-k", "4", "--method", "word", "--json"],
     QuickQuestion("a.sqlite", 7, 4, "word", "angular", True)),
    (["--db=b.sqlite", "--index", "flat", "similar", "--json", "--id=12", "--measure",
      "magnitude", "--dense", "word"],
     QuickQuestion("b.sqlite", 12, 10, "hybrid", "magnitude", True)),
])
def test_the_questions_it_takes(args: list[str], expected: QuickQuestion) -> None:
    assert quick_question(args, {"TASKKB_DB": "env.sqlite"}) == expected


@pytest.mark.parametrize("args", [
    ["similar", "file.xml"],                                  # a tree file
    ["similar", "--text", "pick up the cup"],
    ["similar", "--id", "3", "--explain"],
    ["similar", "--id", "3", "--category", "cooking"],
    ["similar", "--id", "3", "--method", "typed"],
    ["similar", "--id", "3", "--dense", "sentence"],
    ["similar", "--id", "3", "--id", "4"],                    # twice
    ["similar", "--id", "x"],
    ["similar", "--id", "-3"],
    ["similar", "--id", "3", "-k", "0"],
    ["similar", "--id", "3", "-k5"],
    ["similar", "--id"],
    ["--index", "hnsw", "similar", "--id", "3"],
    ["--db", "similar", "--id", "3"],                         # 'similar' as a value
    ["show", "3"],
    ["--help"],
    [],
])
def test_every_other_command_line_goes_to_the_cli(args: list[str]) -> None:
    assert quick_question(args, {}) is None


def test_the_index_kind_from_the_environment() -> None:
    assert quick_question(["similar", "--id", "3"], {"TASKKB_INDEX": "hnsw"}) is None
    assert quick_question(["similar", "--id", "3"], {"TASKKB_INDEX": "flat"}) is not None


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("launch") / "kb.sqlite"
    with KnowledgeBase(path) as kb:
        kb.ingest([str(ROOT / "corpus" / "train"), str(ROOT / "corpus" / "test")])
        kb.similar(1, 3)  # the word and lexical indexes written, current
    return path


def _run(module: str, args: list[str]) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TASKKB_")}
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=120, env=env)


@pytest.mark.parametrize("extra", [
    [], ["--method", "word"], ["--json"], ["--method", "word", "--json", "-k", "3"],
    ["--measure", "magnitude"], ["--method", "word", "--measure", "magnitude", "--json"],
    ["--explain"],                     # handed to the CLI
])
def test_same_output_as_the_click_cli(db: Path, extra: list[str]) -> None:
    args = ["--db", str(db), "similar", "--id", "5", *extra]
    fast, full = _run("taskkb.launch", args), _run("taskkb.cli", args)
    assert full.returncode == 0, full.stderr
    assert (fast.returncode, fast.stdout, fast.stderr) == (0, full.stdout, full.stderr)
    answers = json.loads(fast.stdout) if "--json" in extra else fast.stdout.splitlines()[1:]
    assert len(answers) >= 3


def test_a_mistake_is_the_cli_s_one_line(db: Path) -> None:
    args = ["--db", str(db), "similar", "--id", "99999"]
    fast, full = _run("taskkb.launch", args), _run("taskkb.cli", args)
    assert fast.returncode == full.returncode == 1
    assert fast.stderr == full.stderr and fast.stderr.count("\n") == 1
    assert "99999" in fast.stderr and "Traceback" not in fast.stderr


@pytest.mark.parametrize("task_id", ["99999999999999999999", "0"])
def test_an_id_no_task_can_have_is_a_usage_error(db: Path, task_id: str) -> None:
    """An id beyond SQLite's integers (or below 1) is refused by the command line, the same
    from the launcher's fast path as from click's: no traceback from the driver."""
    args = ["--db", str(db), "similar", "--id", task_id]
    fast, full = _run("taskkb.launch", args), _run("taskkb.cli", args)
    assert fast.returncode == full.returncode == 2
    assert fast.stderr == full.stderr and "Traceback" not in fast.stderr
    assert f"{task_id} is not in the range" in fast.stderr


def test_answers_without_click_or_sqlalchemy(db: Path) -> None:
    """Nor FAISS, the knowledge base, hashlib (OpenSSL: the model's checksums are cached),
    or SciPy (a segment's first query is numpy's: taskkb.lexical.kernel)."""
    code = ("import sys; from taskkb.launch import main; "
            f"sys.argv = ['taskkb', '--db', {str(db)!r}, 'similar', '--id', '5']; main(); "
            "print(sorted(m for m in ('click', 'sqlalchemy', 'faiss', 'taskkb.kb', 'hashlib', "
            "'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert out.splitlines()[-1] == "[]"
    assert out.splitlines()[0].split()[:2] == ["rank", "id"]


@pytest.mark.parametrize("module", ["taskkb.launch", "taskkb.cli"])
@pytest.mark.parametrize("extra", [[], ["--explain"]])  # the quick path, and the CLI's
def test_a_closed_pipe_is_quiet(db: Path, module: str, extra: list[str]) -> None:
    """`taskkb similar --id 5 | head -0`: no error message, no traceback, status 1."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("TASKKB_")}
    proc = subprocess.Popen([sys.executable, "-m", module, "--db", str(db), "similar",
                             "--id", "5", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1
    assert err == ""
