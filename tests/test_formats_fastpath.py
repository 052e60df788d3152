"""The reader's shortcuts give what the straightforward path gives.

The BehaviorTree.CPP reader writes each tree's canonical JSON while it builds the nodes (the
tree carries it), shares leaves between files (``btcpp._LEAVES``), classifies the tags of
files without a ``<TreeNodesModel>`` once per process (``btcpp._KINDS_WITHOUT_MODEL``), and
the word rule remembers how identifiers split (``text._split``). Each is checked here
against the plain computation: a walk of the nodes for the JSON, ``json.dumps`` of
``to_dict``, a fresh read with every cache emptied and disabled, and the split itself.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from taskkb import text
from taskkb.errors import FormatError
from taskkb.formats import btcpp, read_file, read_text
from taskkb.tree import Kind, Node, Tree, _node_json, _tree_json

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"


def _walked_json(tree: Tree) -> str:
    """The canonical JSON by the walk over the nodes (no cached text)."""
    return _tree_json(tree.id, _node_json(tree.root))


def _dumped_json(tree: Tree) -> str:
    return json.dumps(tree.to_dict(), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=False)


@pytest.fixture
def no_reader_caches(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The reader with its leaf memo and shared kinds emptied and turned off."""
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()
    monkeypatch.setattr(btcpp, "LEAF_MEMO_SIZE", 0)
    monkeypatch.setattr(btcpp._Builder, "__post_init__", lambda self: None)
    yield
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()


def _corpus_files() -> list[Path]:
    if not CORPORA.is_dir():
        pytest.skip(f"corpora not found at {CORPORA}")
    return [p for p in sorted(CORPORA.rglob("*"))
            if p.is_file() and p.name != "README.md"]


def _read_all(paths: list[Path]) -> dict[Path, tuple[Tree, ...] | str]:
    out: dict[Path, tuple[Tree, ...] | str] = {}
    for p in paths:
        try:
            out[p] = read_file(p).trees
        except FormatError as exc:
            out[p] = str(exc)
    return out


@pytest.mark.shared
def test_corpus_reads_the_same_with_and_without_the_reader_caches(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    paths = _corpus_files()
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()
    warm = _read_all(paths)  # the caches fill as files are read...
    again = _read_all(paths)  # ...and serve the second pass
    assert btcpp._LEAVES and btcpp._KINDS_WITHOUT_MODEL
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()
    monkeypatch.setattr(btcpp, "LEAF_MEMO_SIZE", 0)
    monkeypatch.setattr(btcpp._Builder, "__post_init__", lambda self: None)
    plain = _read_all(paths)
    assert not btcpp._LEAVES and not btcpp._KINDS_WITHOUT_MODEL
    trees = 0
    for p in paths:
        assert warm[p] == again[p] == plain[p], p
        if isinstance(plain[p], tuple):
            for a, b, c in zip(warm[p], again[p], plain[p], strict=True):
                assert a.canonical_json() == b.canonical_json() == c.canonical_json(), p
                assert hash(a.root) == hash(c.root)
                trees += 1
    assert trees > 900


@pytest.mark.shared
def test_json_written_while_building_is_the_walked_and_the_dumped_json() -> None:
    checked = 0
    for p in _corpus_files():
        try:
            doc = read_file(p)
        except FormatError:
            continue
        for tree in (*doc.trees, *doc.included_trees):
            written = tree.canonical_json()
            assert written == _walked_json(tree) == _dumped_json(tree), (p, tree.id)
            rebuilt = Tree(tree.id, tree.root)  # the same value, without the written text
            assert rebuilt == tree and rebuilt.canonical_json() == written
            checked += 1
    assert checked > 900


def test_a_tree_linked_after_reading_is_not_given_its_unlinked_json() -> None:
    xml = """<root BTCPP_format="4" main_tree_to_execute="Main">
      <BehaviorTree ID="Main"><Sequence><SubTree ID="Sub" x="1"/><Go/></Sequence></BehaviorTree>
      <BehaviorTree ID="Sub"><Wait msec="5"/></BehaviorTree></root>"""
    doc = read_text(xml, fmt="xml")
    main = doc.tree("Main")
    assert main.root.children[0].children  # linked: the SubTree node holds Sub's top node
    assert main.canonical_json() == _walked_json(main) == _dumped_json(main)
    assert '"Wait"' in main.canonical_json()


def test_a_leaf_named_after_its_own_tree_does_not_leak_into_other_trees(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``<X/>`` inside tree X is an action; in another tree of a file that defines X it is
    a reference to X. The leaf memo must keep the two apart, in either order."""
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()
    own_first = """<root BTCPP_format="4">
      <BehaviorTree ID="X"><Sequence><X/><Go/></Sequence></BehaviorTree>
      <BehaviorTree ID="Y"><Sequence><X/><Go/></Sequence></BehaviorTree></root>"""
    other_first = own_first.replace('ID="X"', 'ID="Z"').replace('ID="Y"', 'ID="X"')
    for xml in (own_first, other_first, own_first):
        doc = read_text(xml, fmt="xml")
        for tree in doc.trees:
            kid = tree.root.children[0]
            if tree.id == "X":
                assert kid.kind is Kind.ACTION and not kid.children
            else:  # a reference to X, linked to X's top node
                assert kid.kind is Kind.SUBTREE and kid.children
            assert tree.canonical_json() == _dumped_json(tree)
    # and the same leaf in a file without tree X is an action again
    lone = read_text('<root BTCPP_format="4"><BehaviorTree ID="T"><Sequence><X/><Go/>'
                     "</Sequence></BehaviorTree></root>", fmt="xml")
    assert lone.trees[0].root.children[0].kind is Kind.ACTION
    assert not lone.has_subtrees


def test_shared_kinds_follow_each_files_model_and_tree_ids() -> None:
    btcpp._LEAVES.clear()
    btcpp._KINDS_WITHOUT_MODEL.clear()
    plain = '<root BTCPP_format="4"><BehaviorTree ID="T"><Fancy><Go/></Fancy></BehaviorTree></root>'
    modelled = plain.replace("</root>", '<TreeNodesModel><Decorator ID="Fancy"/>'
                             "</TreeNodesModel></root>")
    as_tree = plain.replace("</root>", '<BehaviorTree ID="Go"><Wait/></BehaviorTree></root>')
    for _ in range(2):  # the second round reads with the kinds of the first
        a = read_text(plain, fmt="xml").trees[0].root
        b = read_text(modelled, fmt="xml").trees[0].root
        c = read_text(as_tree, fmt="xml").tree("T").root
        assert (a.kind, a.children[0].kind) == (Kind.CONTROL, Kind.ACTION)
        assert (b.kind, b.children[0].kind) == (Kind.DECORATOR, Kind.ACTION)
        assert (c.kind, c.children[0].kind) == (Kind.CONTROL, Kind.SUBTREE)
    assert ("Fancy", True, False) in btcpp._KINDS_WITHOUT_MODEL  # from the files without one


def test_memo_hits_are_equal_values_and_errors_still_raise(no_reader_caches: None,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    monkeypatch.setattr(btcpp, "LEAF_MEMO_SIZE", 8)
    xml = ('<root BTCPP_format="4"><BehaviorTree ID="T"><Sequence>'
           '<Go a="1" b="2"/><Go b="2" a="1"/><Go a="1" b="2"/><Action ID="Go" a="1" b="2"/>'
           "</Sequence></BehaviorTree></root>")
    first = read_text(xml, fmt="xml").trees[0]
    second = read_text(xml, fmt="xml").trees[0]
    kids = first.root.children
    assert kids[0] is kids[2]  # the same attributes as written: one shared node
    assert kids[0] == kids[1] == kids[3] == Node(Kind.ACTION, "Go", None, {"a": "1", "b": "2"})
    assert second == first and second.canonical_json() == _dumped_json(first)
    assert len(btcpp._LEAVES) <= 8
    bad = xml.replace('<Go a="1" b="2"/>', '<Inverter a="1"/>', 1)  # a decorator without child
    with pytest.raises(FormatError, match="must have exactly one child"):
        read_text(bad, fmt="xml")


@pytest.mark.parametrize("ident", ["ComputePathToPose", "HTTPRequest", "Spin3Times", "a_b-c",
                                   "ÉtatInitial", "", "  spaced  out ", "x.y/z:w"])
def test_split_identifier_remembered_is_the_split(ident: str) -> None:
    words: list[str] = []
    for chunk in text._SEPARATORS.split(ident):
        if chunk:
            words.extend(text._ASCII_WORD.findall(chunk) if chunk.isascii()
                         else text._split_chunk(chunk))
    for lowercase in (True, False):
        expected = [w.lower() for w in words] if lowercase else words
        got = text.split_identifier(ident, lowercase)
        assert got == expected
        got.append("mutated")  # a fresh list each time: the remembered split is untouched
        assert text.split_identifier(ident, lowercase) == expected
