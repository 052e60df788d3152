"""A damaged lexical main file: ``LexicalIndex.load`` refuses it, or a query by a stored
task's id (``LexicalIndex.task_query``, which reads the task's row from the file) refuses the
row and the caller reads the task's terms from the store; never a wrong query vector.

Each test damages one value of a saved file: a count (which only ``task_query`` reads), a
row boundary, a repeated position; and, end to end, a knowledge base answers as from the
undamaged file.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from test_lexical import _main_file_layout, random_docs

from taskkb.kb import KnowledgeBase
from taskkb.lexical import LexicalIndex

ROOT = Path(__file__).resolve().parents[1]


def _by_row(raw: bytes, offsets: dict[str, int], index: LexicalIndex
            ) -> tuple[np.ndarray, np.ndarray]:
    """A saved main file's row starts and posting positions (copies)."""
    starts = np.frombuffer(bytes(raw[offsets["starts"]:offsets["starts"]
                                     + 8 * (len(index) + 1)]), "<i8").copy()
    positions = np.frombuffer(bytes(raw[offsets["positions"]:offsets["positions"]
                                        + 4 * index.postings]), "<i4").copy()
    return starts, positions


def _saved(tmp_path: Path) -> tuple[dict[int, dict[str, float]], Path, bytearray,
                                    dict[str, int], np.ndarray, np.ndarray, LexicalIndex]:
    docs = random_docs(60, 30)
    index = LexicalIndex.build(docs)
    path = tmp_path / "x.idx"
    index.save(path)
    raw = bytearray(path.read_bytes())
    _, offsets = _main_file_layout(raw)
    starts, positions = _by_row(raw, offsets, index)
    return dict(docs), path, raw, offsets, starts, positions, index


@pytest.mark.parametrize("wrong", [10**6, -1, "another row's"])
def test_a_damaged_row_position_gives_no_task_query(tmp_path: Path, wrong: object) -> None:
    """A posting position of a row that is out of range, or another row's, is not read as
    the task's terms (the caller analyses the task's stored tree instead)."""
    docs, path, raw, offsets, starts, positions, _ = _saved(tmp_path)
    # A position of row 1 put where row 0's first one is.
    value = int(positions[starts[1]]) if wrong == "another row's" else wrong
    at = offsets["positions"] + 4 * int(starts[0])
    raw[at : at + 4] = np.array([value], "<i4").tobytes()
    path.write_bytes(bytes(raw))
    loaded = LexicalIndex.load(path)
    first, second = (int(i) for i in loaded.ids[:2])
    assert loaded.task_query(first) is None
    undamaged = loaded.task_query(second)
    expected = loaded.query(docs[second])
    assert undamaged is not None
    assert undamaged.columns.tolist() == expected.columns.tolist()
    assert undamaged.weights.tolist() == expected.weights.tolist()


def _refused_or_right(path: Path, docs: dict[int, dict[str, float]]) -> None:
    """The damaged file is refused, or the first row's query is refused or right."""
    try:
        loaded = LexicalIndex.load(path)
    except ValueError:
        return  # refused: rebuilt by the knowledge base
    first = int(loaded.ids[0])
    got = loaded.task_query(first)
    if got is None:
        return  # refused: the caller analyses the stored tree instead
    want = loaded.query(docs[first])
    assert got.columns.tolist() == want.columns.tolist()
    assert np.array_equal(got.weights, want.weights)


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), 7.0])
def test_a_damaged_count_in_the_main_file_gives_no_wrong_task_query(
        tmp_path: Path, value: float) -> None:
    """One count of the first row's postings damaged (tf, which scores, left as it was)."""
    docs, path, raw, offsets, starts, positions, _ = _saved(tmp_path)
    p = int(positions[starts[0]])
    at = offsets["counts"] + 4 * p
    assert float(np.frombuffer(bytes(raw[at:at + 4]), "<f4")[0]) != value
    raw[at:at + 4] = np.array([value], "<f4").tobytes()
    path.write_bytes(bytes(raw))
    with np.errstate(all="ignore"):
        _refused_or_right(path, docs)


def test_a_shifted_row_start_gives_no_wrong_task_query(tmp_path: Path) -> None:
    """``starts[1]`` one lower: row 0's last posting is put in row 1's slice. Every check
    at load passes (starts ascending, from 0 to the postings) and every position left in
    row 0's slice is one of row 0's: its query loses a term."""
    docs, path, raw, offsets, starts, _, _ = _saved(tmp_path)
    assert starts[1] - starts[0] >= 2
    starts[1] -= 1
    raw[offsets["starts"]:offsets["starts"] + 8 * len(starts)] = starts.tobytes()
    path.write_bytes(bytes(raw))
    _refused_or_right(path, docs)


def test_a_repeated_row_position_gives_no_wrong_task_query(tmp_path: Path) -> None:
    """Row 0's second position replaced by its first: each is a posting of row 0, so the
    row check passes, and the query has a column twice."""
    docs, path, raw, offsets, starts, positions, _ = _saved(tmp_path)
    assert starts[1] - starts[0] >= 2
    positions[starts[0] + 1] = positions[starts[0]]
    raw[offsets["positions"]:offsets["positions"] + 4 * len(positions)] = positions.tobytes()
    path.write_bytes(bytes(raw))
    _refused_or_right(path, docs)


def test_a_knowledge_base_does_not_answer_from_a_damaged_count(tmp_path: Path) -> None:
    """End to end: one count of a task's row zeroed in the saved tree-profile file. The
    lexical answers by its id should be those of the undamaged file (refused and rebuilt,
    or the row read from the store); they come back empty (a NaN query vector), and the
    hybrid answers fall back to the dense signal alone."""
    work = tmp_path / "kb"
    work.mkdir()
    url = f"sqlite:///{work / 'kb.sqlite'}"
    kb = KnowledgeBase(url)
    kb.ingest([str(ROOT / "corpus" / "train")])
    lexical = kb.sync_lexical("tree", save=True)
    task = kb.store.task_ids()[0]
    good_lexical = [(r.id, r.score) for r in kb.similar(task, 5, method="lexical")]
    good_hybrid = [r.id for r in kb.similar(task, 5, method="hybrid")]
    assert good_lexical
    path = kb._lexical_path("tree")
    assert path is not None and path.exists()
    kb.close()

    raw = bytearray(path.read_bytes())
    _, offsets = _main_file_layout(raw)
    starts, positions = _by_row(raw, offsets, lexical)
    row = int(np.searchsorted(lexical.ids, task))
    p = int(positions[starts[row]])
    raw[offsets["counts"] + 4 * p:offsets["counts"] + 4 * p + 4] = \
        np.array([0.0], "<f4").tobytes()
    path.write_bytes(bytes(raw))

    fresh = KnowledgeBase(url)
    try:
        with np.errstate(all="ignore"):
            assert [(r.id, r.score) for r in fresh.similar(task, 5, method="lexical")] \
                == good_lexical
            assert [r.id for r in fresh.similar(task, 5, method="hybrid")] == good_hybrid
    finally:
        fresh.close()
        shutil.rmtree(work, ignore_errors=True)
