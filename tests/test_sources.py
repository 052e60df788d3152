"""One stored copy of each source text (schema 0002): shared by the trees of a file, deleted
when no task refers to it any more, and shown back as each task's own element."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa

from taskkb.errors import TaskKBError
from taskkb.store import TaskRecord, open_store
from taskkb.tree import Kind, Node, Tree

FILE = """<root BTCPP_format="4" main_tree_to_execute="A">
  <!-- the file's own comment -->
  <BehaviorTree ID="A">
    <!-- A's comment -->
    <Sequence><Pick/><SubTree ID="B"/></Sequence>
  </BehaviorTree>
  <BehaviorTree ID="B"><Place/></BehaviorTree>
</root>
"""


def _tree(tid: str, action: str) -> Tree:
    return Tree(tid, Node(Kind.SEQUENCE, "Sequence", children=(Node(Kind.ACTION, action),)))


def _sources(store) -> list[tuple[str, int]]:
    with store.engine.connect() as conn:
        return sorted(conn.exec_driver_sql("SELECT hash, size FROM sources").fetchall())


def test_the_trees_of_a_file_share_one_stored_copy_of_it(db_url: str) -> None:
    store = open_store(db_url)
    text = "<root>" + "x" * 5000 + "</root>"
    recs = [TaskRecord.from_tree(_tree(t, f"Act{t}"), "f.xml", source_xml=text) for t in "PQR"]
    outs = store.add_tasks(recs)
    assert len(_sources(store)) == 1
    assert _sources(store)[0][1] == len(text.encode("utf-8"))
    n, size, stored = store.source_stats()
    assert (n, size) == (1, len(text)) and stored < size / 10  # compressed
    assert [t.source_xml for t in store.get_tasks([o.task_id for o in outs])] == [text] * 3
    # A copy of the same text under another name is the same source.
    store.add_tasks([TaskRecord.from_tree(_tree("S", "ActS"), "g.xml", source_xml=text)])
    assert len(_sources(store)) == 1


def test_a_source_goes_when_no_task_refers_to_it(db_url: str) -> None:
    store = open_store(db_url)
    old, new = "<root><!-- v1 --></root>", "<root><!-- v2 --></root>"
    a, b = (TaskRecord.from_tree(_tree(t, f"Act{t}"), "f.xml", source_xml=old) for t in "AB")
    out_a, out_b = store.add_tasks([a, b])
    first = _sources(store)
    # One tree of the file changes: its task takes the new text; the other still holds v1.
    changed = TaskRecord.from_tree(_tree("A", "Other"), "f.xml", source_xml=new)
    [upd] = store.add_tasks([changed])
    assert upd.status == "updated" and upd.task_id == out_a.task_id
    assert len(_sources(store)) == 2 and first[0] in _sources(store)
    # The other changes too: nothing refers to v1 any more, and it is gone.
    store.add_tasks([TaskRecord.from_tree(_tree("B", "Else"), "f.xml", source_xml=new)])
    assert len(_sources(store)) == 1 and first[0] not in _sources(store)
    store.remove_tasks([out_a.task_id, out_b.task_id])
    assert _sources(store) == []
    with store.engine.connect() as conn:  # and no task refers to a missing source
        dangling = conn.execute(sa.text(
            "SELECT COUNT(*) FROM tasks t LEFT JOIN sources s ON s.id = t.source_id "
            "WHERE t.source_id IS NOT NULL AND s.id IS NULL")).scalar()
    assert dangling == 0


def test_show_prints_a_tasks_own_element_or_its_file(tmp_path: Path) -> None:
    f = tmp_path / "lib.xml"
    f.write_text(FILE)
    db = tmp_path / "kb.sqlite"
    cli = [sys.executable, "-m", "taskkb.cli", "--db", str(db)]
    subprocess.run([*cli, "ingest", str(f)], check=True, capture_output=True)
    from taskkb.kb import KnowledgeBase

    kb = KnowledgeBase(str(db))
    ids = {t.tree_id: t.id for t in kb.store.find_tasks()}
    assert set(ids) >= {"A", "B"}
    shown = subprocess.run([*cli, "show", str(ids["A"]), "--source"], check=True,
                           capture_output=True, text=True).stdout
    start = FILE.index('<BehaviorTree ID="A">')
    assert shown == FILE[start : FILE.index("</BehaviorTree>", start) + 15] + "\n"
    assert "<!-- A's comment -->" in shown and "file's own" not in shown
    b = subprocess.run([*cli, "show", str(ids["B"]), "--source"], check=True,
                       capture_output=True, text=True).stdout
    assert b == '<BehaviorTree ID="B"><Place/></BehaviorTree>\n'
    whole = subprocess.run([*cli, "show", str(ids["B"]), "--file"], check=True,
                           capture_output=True, text=True).stdout
    assert whole == FILE
    assert kb.source_of(ids["A"], whole_file=True) == FILE


def test_an_edit_outside_a_tree_reaches_its_stored_source(db_url: str, tmp_path: Path) -> None:
    """A file edited only in a comment: its trees are unchanged (duplicates), but their
    stored source is the new text (`show --source`), the old copy goes, and the lexical
    index reads the new comment."""
    from taskkb.kb import KnowledgeBase

    f = tmp_path / "a.xml"
    f.write_text(FILE.replace("A's comment", "grasp the mug"))
    with KnowledgeBase(db_url) as kb:
        kb.ingest([str(f)], jobs=0)
        a = next(t.id for t in kb.store.find_tasks(tree_id="A"))
        with pytest.raises(TaskKBError, match="no term of the query"):
            kb.similar("kettle", 3, method="lexical")
        before = kb.store.revision()
        f.write_text(FILE.replace("A's comment", "pour the kettle"))
        report = kb.ingest([str(f)], jobs=0)
        assert report.duplicates == 2 and report.stored == report.updated == 0
        assert kb.store.revision() == before + 1
        assert "pour the kettle" in kb.source_of(a) and "mug" not in kb.source_of(a)
        assert kb.source_of(a, whole_file=True) == f.read_text()
        assert kb.store.source_stats()[0] == 1  # the old text is gone
        assert [r.id for r in kb.similar("kettle", 3, method="lexical")] == [a]
        again = kb.store.revision()
        kb.ingest([str(f)], jobs=0)  # nothing changed at all: no write
        assert kb.store.revision() == again
