"""Property-based tests (hypothesis): trees of every node kind the reader knows, names in any
Unicode that XML (or JSON) can hold, ports and linked sub-trees.

* XML and JSON round trips keep each tree's content hash (write -> read -> same hash);
* ``word`` and ``typed`` are linear: the vector of a tree with a replaced sub-tree is
  ``h_src - h_src_sub / k + h_tgt_sub / k`` with ``k`` computed here from the tree's shape
  (and through ``taskkb.transfer`` itself);
* Eq. (4) and (5) stay in range and are symmetric;
* ingesting the same files twice changes nothing (tasks, vectors, revision).

The hypothesis profiles (example counts, no example database in CI) are in tests/conftest.py;
the families and their figures in docs/reliability.md.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from taskkb import catalog
from taskkb.errors import FormatError
from taskkb.formats import read_text, write_json, write_xml
from taskkb.methods.typed import TypedMethod
from taskkb.methods.word import WordMethod
from taskkb.similarity import (
    angular_matrix,
    angular_similarity,
    cosine_matrix,
    magnitude_matrix,
    magnitude_similarity,
)
from taskkb.tree import Kind, Node, Tree, format_path
from taskkb.tree import Path as TreePath

A, C, SEQ, FB, PAR, CTL, DEC, SUB = (
    Kind.ACTION, Kind.CONDITION, Kind.SEQUENCE, Kind.FALLBACK, Kind.PARALLEL, Kind.CONTROL,
    Kind.DECORATOR, Kind.SUBTREE,
)

# ---------------------------------------------------------------------------- characters
#
# XML 1.0 Char: #x9 | #xA | #xD | [#x20-#xD7FF] | [#xE000-#xFFFD] | [#x10000-#x10FFFF].
# JSON holds any Unicode scalar value (no lone surrogate: not text, refused by the reader).

XML_CHAR = st.one_of(
    st.sampled_from("\t\n\r &<>\"'{}=/"),
    st.characters(min_codepoint=0x20, max_codepoint=0xD7FF, blacklist_categories=("Cs",)),
    st.characters(min_codepoint=0xE000, max_codepoint=0xFFFD),
    st.characters(min_codepoint=0x10000, max_codepoint=0x10FFFF),
)
JSON_CHAR = st.characters(blacklist_categories=("Cs",))

# Words GloVe knows, so that most vectors are not zero (and a few it does not).
WORDS = ("Pick", "Place", "MoveBase", "OpenGripper", "IsDoorOpen", "ComputePathToPose",
         "pour_water", "cut-apple", "Weld Seam", "Schweißen", "取る", "Überprüfen", "robot",
         "Wait", "IsBatteryLow", "grasp3Times", "zzqx")


def xml_text(min_size: int = 0, max_size: int = 10) -> st.SearchStrategy[str]:
    """Any string XML can carry (as an attribute value)."""
    return st.text(XML_CHAR, min_size=min_size, max_size=max_size)


def _ids(kind: Kind) -> list[str]:
    return sorted(i for i, t in catalog.KNOWN.items() if t.kind is kind)


SEQ_IDS, FB_IDS, PAR_IDS = _ids(SEQ), _ids(FB), _ids(PAR)
CTL_IDS, DEC_IDS = _ids(CTL), _ids(DEC)
LEAF_IDS = _ids(A) + _ids(C)
ALL_KNOWN = sorted(catalog.KNOWN)

custom_id = st.one_of(st.sampled_from(WORDS), xml_text(1, 12), st.sampled_from(ALL_KNOWN))
# A custom control node's ID: anything but an ID the catalog knows as a sequence, fallback
# or parallel (<Control ID="Sequence"> *is* a sequence).
control_id = st.one_of(st.sampled_from(CTL_IDS), custom_id).filter(
    lambda i: (catalog.lookup(i) is None or not catalog.lookup(i).kind.is_composite
               or catalog.lookup(i).kind is CTL))
ASCII_NAME = st.from_regex(r"[A-Za-z_][A-Za-z0-9_.\-]{0,8}", fullmatch=True)
port_key = st.one_of(  # Unicode names one time in four
    ASCII_NAME, ASCII_NAME, ASCII_NAME,
    st.text(st.characters(whitelist_categories=("Lu", "Ll", "Lo")), min_size=1, max_size=6),
).filter(lambda k: k not in ("ID", "name"))
ports_of = st.dictionaries(port_key, xml_text(max_size=8), max_size=3)
names = st.one_of(st.none(), st.sampled_from(WORDS), xml_text(max_size=10))
EXT = "Ext:"  # prefix of unresolved sub-tree IDs: no written tree has it


def xml_nodes(library: dict[str, Node], depth: int = 4) -> st.SearchStrategy[Node]:
    """Nodes the BehaviorTree.CPP writer can carry: every kind; sub-tree references linked
    to ``library`` (ID -> linked top node) or left unresolved (``EXT`` IDs)."""
    leaf = st.builds(Node, st.sampled_from([A, C]),
                     st.one_of(custom_id, st.sampled_from(LEAF_IDS)), names, ports_of)
    unresolved = st.builds(Node, st.just(SUB), st.builds(lambda s: EXT + s, xml_text(0, 8)),
                           names, ports_of)
    base = [leaf, unresolved]
    if library:
        base.append(st.sampled_from(sorted(library)).flatmap(
            lambda ref: st.builds(Node, st.just(SUB), st.just(ref), names, ports_of,
                                  st.just((library[ref],)))))
    if depth <= 1:
        return st.one_of(base)
    child = xml_nodes(library, depth - 1)
    kids = st.lists(child, min_size=1, max_size=4).map(tuple)

    def composite(kind: Kind, ids: st.SearchStrategy[str]) -> st.SearchStrategy[Node]:
        return st.builds(Node, st.just(kind), ids, names, ports_of, kids)

    return st.one_of(
        *base,
        composite(SEQ, st.sampled_from(SEQ_IDS)),
        composite(FB, st.sampled_from(FB_IDS)),
        composite(PAR, st.sampled_from(PAR_IDS)),
        composite(CTL, control_id),
        st.builds(Node, st.just(DEC), st.one_of(st.sampled_from(DEC_IDS), custom_id), names,
                  ports_of, child.map(lambda c: (c,))),
    )


tree_id = xml_text(1, 10).filter(lambda s: not s.startswith(EXT))


@st.composite
def xml_documents(draw: st.DrawFn, max_library: int = 2, max_trees: int = 2,
                  ids_from: st.SearchStrategy[str] = tree_id) -> list[Tree]:
    """The trees of one file: sub-tree definitions (each may use earlier ones), then the
    trees that use them; tree IDs distinct."""
    ids = draw(st.lists(ids_from, min_size=1, max_size=max_library + max_trees, unique=True))
    n_lib = draw(st.integers(0, min(max_library, len(ids) - 1)))
    library: dict[str, Node] = {}
    trees: list[Tree] = []
    for i, tid in enumerate(ids):
        root = draw(xml_nodes(dict(library), depth=3))
        if i < n_lib:
            library[tid] = root
        trees.append(Tree(tid, root))
    return trees


def json_nodes(depth: int = 4) -> st.SearchStrategy[Node]:
    """Any node the tree model accepts (JSON is read as it is: no linking, no kind rules
    beyond Node's own), with any Unicode text."""
    text = st.text(JSON_CHAR, max_size=10)
    jports = st.dictionaries(text, text, max_size=3)
    jnames = st.one_of(st.none(), text)
    leaf = st.builds(Node, st.sampled_from([A, C, SUB, SEQ, FB, PAR, CTL, DEC]), text, jnames,
                     jports)
    if depth <= 1:
        return leaf
    child = json_nodes(depth - 1)
    many = st.builds(Node, st.sampled_from([SEQ, FB, PAR, CTL]), text, jnames, jports,
                     st.lists(child, min_size=1, max_size=4).map(tuple))
    one = st.builds(Node, st.sampled_from([DEC, SUB]), text, jnames, jports,
                    child.map(lambda c: (c,)))
    return st.one_of(leaf, many, one)


def scaled(fraction: float) -> settings:
    """A share of the profile's example count (tests/conftest.py: dev, ci, long), for the
    tests whose examples cost a database or a knowledge base each."""
    return settings(max_examples=max(5, int(settings.default.max_examples * fraction)))


def _unwritable_key(trees: list[Tree], exc: FormatError) -> bool:
    """The one refusal these trees may meet: a port name that is not an XML name (some
    Unicode letters are word characters to Python but not name characters to XML), which
    no attribute can carry."""
    return "cannot be an XML attribute" in exc.reason and any(
        not k.isascii() for t in trees for _, n in t.walk() for k, _ in n.ports)


# ---------------------------------------------------------------------------- round trips

_ODD = Node(SEQ, "Sequence", children=(Node(C, "²"), Node(DEC, "①", children=(Node(A, "a"),))))


@example([Tree("T", Node(A, "µ", ports={"x": "1"}))])  # a word to Python, no XML name
@example([Tree("S", _ODD), Tree("T", Node(SUB, "S", children=(_ODD,)))])
@given(xml_documents())
def test_xml_round_trip_keeps_every_content_hash(trees: list[Tree]) -> None:
    try:
        text = write_xml(trees, main=trees[-1].id)
    except FormatError as exc:
        if not _unwritable_key(trees, exc):
            raise
        event("writer refused a Unicode port name")
        assume(False)
    doc = read_text(text, source="written.xml", fmt="xml")
    back = {t.id: t for t in doc.trees}
    assert set(back) == {t.id for t in trees}
    for tree in trees:
        assert back[tree.id] == tree
        assert back[tree.id].content_hash == tree.content_hash
    if trees[-1].id == trees[-1].id.strip():  # the reader strips main_tree_to_execute
        assert doc.main_tree_id == trees[-1].id
    assert doc.unresolved == {n.id for t in trees for _, n in t.walk()
                              if n.kind is SUB and not n.children}
    # Then through JSON and XML again: the hashes do not drift.
    again = read_text(write_json(list(doc.trees)), fmt="json").trees
    last = read_text(write_xml(list(again)), fmt="xml").trees
    assert [t.content_hash for t in last] == [t.content_hash for t in doc.trees]


@given(st.lists(st.builds(Tree, st.text(JSON_CHAR, max_size=8), json_nodes()), min_size=1,
                max_size=3, unique_by=lambda t: t.id))
def test_json_round_trip_keeps_every_content_hash(trees: list[Tree]) -> None:
    main = trees[0].id
    doc = read_text(write_json(trees, main=main), source="written.json", fmt="json")
    assert [t.content_hash for t in doc.trees] == [t.content_hash for t in trees]
    assert doc.trees == tuple(trees)
    assert doc.main_tree_id == main


# ---------------------------------------------------------------------------- linearity


@pytest.fixture(scope="module")
def word() -> WordMethod:
    return WordMethod()  # GloVe 6B 50d, in-package; loaded once for the module


@pytest.fixture(scope="module")
def typed(word: WordMethod) -> TypedMethod:
    return TypedMethod(vectors=word._wv())


def independent_k(root: Node, path: TreePath) -> float:
    """1 / (product over the path's strict ancestors of each position's factor), from the
    paper's AGG as docs/embeddings.md states it: ``exp(-i/5) / m`` under a control node of
    ``m`` children, 1 under a decorator or a sub-tree reference (they pass their child on)."""
    weight = 1.0
    node = root
    for i in path:
        if node.kind not in (DEC, SUB):
            weight *= math.exp(-i / 5.0) / len(node.children)
        node = node.children[i]
    return 1.0 / weight


def no_role_above(root: Node, path: TreePath) -> bool:
    """True when every strict ancestor is a sequence or a sub-tree reference: the typed
    method's factor is then a scalar."""
    node = root
    for i in path:
        if node.kind not in (SEQ, SUB):
            return False
        node = node.children[i]
    return True


@st.composite
def replacements(draw: st.DrawFn) -> tuple[Tree, TreePath, Node]:
    """A tree, the path of one of its nodes, and a sub-tree to put there."""
    root = draw(xml_nodes({}, depth=4))
    paths = [p for p, _ in root.walk()]
    path = draw(st.sampled_from(paths))
    new = draw(xml_nodes({}, depth=3))
    return Tree("T", root), path, new


def _close(actual: np.ndarray, expected: np.ndarray, *parts: np.ndarray) -> None:
    """Equal up to float32 rounding of the vectors involved."""
    scale = sum(float(np.abs(p).max(initial=0.0)) for p in parts) + 1e-6
    np.testing.assert_allclose(actual, expected, rtol=0, atol=4e-6 * scale)


@given(replacements())
def test_word_vector_of_a_replaced_tree_is_the_transfer_formula(
    word: WordMethod, case: tuple[Tree, TreePath, Node]
) -> None:
    src, path, new = case
    k = independent_k(src.root, path)
    assert word.path_weight(src, path) == pytest.approx(1.0 / k, rel=1e-12)
    old = src.node_at(path)
    h_src, h_old, h_new, h_rep = (v.astype(np.float64) for v in word.embed(
        [src, old, new, src.replace(path, new)]).vectors)
    _close(h_rep, h_src - h_old / k + h_new / k, h_src, h_old / k, h_new / k)


@given(replacements())
def test_typed_vector_of_a_replaced_tree_is_the_transfer_formula(
    typed: TypedMethod, case: tuple[Tree, TreePath, Node]
) -> None:
    src, path, new = case
    k = independent_k(src.root, path)
    old = src.node_at(path)
    h_src, h_old, h_new, h_rep = (v.astype(np.float64) for v in typed.embed(
        [src, old, new, src.replace(path, new)]).vectors)
    d = typed.word_dim
    # The first block is the word method's vector: the scalar formula holds there always.
    _close(h_rep[:d], h_src[:d] - h_old[:d] / k + h_new[:d] / k, h_src, h_old / k, h_new / k)
    scalar = no_role_above(src.root, path)
    assert typed.path_is_scalar(src, path) == scalar
    event("scalar k" if scalar else "matrix factor")
    if scalar:
        _close(h_rep, h_src - h_old / k + h_new / k, h_src, h_old / k, h_new / k)
    else:  # the factor is a matrix (roles above the path): the method's own map
        est = h_src - typed.to_context(src, path, h_old) + typed.to_context(src, path, h_new)
        _close(h_rep, est, h_src, h_old / k, h_new / k)


@pytest.fixture(scope="module")
def transfer_kb(tmp_path_factory: pytest.TempPathFactory, word: WordMethod,
                typed: TypedMethod):
    from taskkb.kb import KnowledgeBase

    root = Path(__file__).resolve().parents[1] / "corpus" / "train"
    db = tmp_path_factory.mktemp("properties") / "kb.sqlite"
    with KnowledgeBase(db, methods={"word": word, "typed": typed}) as kb:
        kb.ingest([str(root)], methods=("word", "typed"), jobs=0)
        yield kb


@scaled(0.25)
@given(case=replacements(), method=st.sampled_from(["word", "typed"]))
def test_transfer_derives_k_and_its_estimate_is_the_replaced_tree(
    transfer_kb, case: tuple[Tree, TreePath, Node], method: str
) -> None:
    """Through taskkb.transfer itself: its derived k is the one computed here, and its
    estimate is the replaced tree's vector."""
    from taskkb.transfer import transfer

    src, path, new = case
    result = transfer(transfer_kb, src, format_path(path) or "/", Tree("New", new),
                      method=method, k=1)
    assert result.exact and result.path == path
    m = transfer_kb.method(method)
    if method == "word" or no_role_above(src.root, path):
        assert result.derived_factor == pytest.approx(independent_k(src.root, path), rel=1e-9)
    else:
        assert result.derived_factor is None
    h_rep = m.embed([src.replace(path, new)]).vectors[0].astype(np.float64)
    h_src = m.embed([src]).vectors[0].astype(np.float64)
    _close(result.estimate, h_rep, h_src, h_rep)


# ---------------------------------------------------------------------------- Eq. (4), (5)

finite = st.floats(min_value=-1e100, max_value=1e100, allow_nan=False, allow_infinity=False)
vectors = st.integers(1, 8).flatmap(lambda d: st.tuples(
    hnp.arrays(np.float64, d, elements=finite),
    hnp.arrays(np.float64, d, elements=finite)))


@given(vectors)
@example((np.array([2.99325548e-157]), np.array([2.99325548e-157])))  # found in a README run
@example((np.array([2.18927467e-161, 2.18927467e-161]), np.array([0.0, 1.0])))  # and in a soak
@example((np.array([8.13607122e-262]), np.array([0.0])))  # its norm's square underflows to 0
def test_measures_are_in_range_symmetric_and_one_on_the_diagonal(
    pair: tuple[np.ndarray, np.ndarray]
) -> None:
    u, v = pair
    for fn, low in ((angular_similarity, -1.0), (magnitude_similarity, 0.0)):
        s = fn(u, v)
        assert math.isfinite(s) and low <= s <= 1.0
        assert fn(v, u) == pytest.approx(s, abs=1e-12)
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    assert magnitude_similarity(u, u) == pytest.approx(1.0, abs=1e-12)  # zero included
    if u.any():  # however small: a vector of tiny components is not a zero vector
        assert angular_similarity(u, u) == pytest.approx(1.0, abs=1e-6)
    else:  # the documented rule: a zero vector's cosine with anything is 0
        assert angular_similarity(u, v) == 0.0 == angular_similarity(u, u)
    # Independently: Eq. (4) from the cosine, Eq. (5) from the lengths. The cosine of
    # vectors scaled to a largest component of 1 first: a norm of tiny components squares
    # them into subnormal numbers, which keep too few digits for a cosine of 1 - 1e-11.
    if u.any() and v.any():
        us, vs = u / np.max(np.abs(u)), v / np.max(np.abs(v))
        cos = float(np.clip(np.dot(us / np.linalg.norm(us), vs / np.linalg.norm(vs)), -1.0, 1.0))
        assert angular_similarity(u, v) == pytest.approx(1 - 2 * math.acos(cos) / math.pi,
                                                         abs=1e-6)
    if max(nu, nv) > 0:
        assert magnitude_similarity(u, v) == pytest.approx(1 - abs(nu - nv) / max(nu, nv),
                                                           abs=1e-12)


@given(st.tuples(st.integers(1, 4), st.integers(1, 4), st.integers(1, 6)).flatmap(
    lambda s: st.tuples(hnp.arrays(np.float64, (s[0], s[2]), elements=finite),
                        hnp.arrays(np.float64, (s[1], s[2]), elements=finite))))
def test_matrix_forms_are_the_pairwise_measures(pair: tuple[np.ndarray, np.ndarray]) -> None:
    a, b = pair
    # Eq. (4) is ill-conditioned near parallel vectors (arccos' slope is unbounded at 1):
    # a matrix product and a single dot sum in different orders, so their cosines differ
    # by rounding (~1e-16), which Eq. (4) turns into up to ~1e-8. So the cosines are held
    # to 1e-12 and Eq. (4) to what that allows; Eq. (5) is well-conditioned: 1e-12.
    c_ab = cosine_matrix(a, b)
    for i in range(len(a)):
        for j in range(len(b)):
            assert c_ab[i, j] == pytest.approx(cosine_matrix(a[i], b[j])[0, 0], abs=1e-12)
    for matrix, single, low, tol in ((angular_matrix, angular_similarity, -1.0, 1e-7),
                                     (magnitude_matrix, magnitude_similarity, 0.0, 1e-12)):
        m = matrix(a, b)
        assert m.shape == (len(a), len(b))
        assert np.all(np.isfinite(m)) and np.all(m >= low) and np.all(m <= 1.0)
        np.testing.assert_allclose(matrix(b, a), m.T, rtol=0, atol=tol)
        for i in range(len(a)):
            for j in range(len(b)):
                assert m[i, j] == pytest.approx(single(a[i], b[j]), abs=tol)
        for i, row in enumerate(a):
            if matrix is magnitude_matrix or np.linalg.norm(row) ** 2 > 0:
                assert matrix(a)[i, i] == pytest.approx(1.0, abs=1e-6)
    c = cosine_matrix(a, b)
    assert np.all(np.abs(c) <= 1.0)


# ---------------------------------------------------------------------------- ingest


def _write_files(folder: Path, docs: list[list[Tree]], as_json: list[bool]) -> int:
    """One file per document; returns the number of trees written (sub-tree definitions
    are trees of their file too)."""
    written = 0
    for n, (trees, js) in enumerate(zip(docs, as_json, strict=True)):
        if js:
            (folder / f"f{n}.json").write_text(write_json(trees), encoding="utf-8")
        else:
            (folder / f"f{n}.xml").write_text(write_xml(trees), encoding="utf-8")
        written += len(trees)
    return written


def _snapshot(kb) -> tuple[int, list, bytes, list]:
    """Revision, tasks (id, tree ID, hash, sources), the vectors' bytes, their ids."""
    tasks = sorted((t.id, t.tree_id, t.content_hash, t.source,
                    tuple(kb.store.sources_of(t.id)))
                   for t in kb.store.find_tasks())
    ids, vecs = kb.vectors("word")
    order = np.argsort(ids)
    return kb.store.revision(), tasks, vecs[order].tobytes(), ids[order].tolist()


def _writable(docs: list[list[Tree]]) -> bool:
    try:
        for trees in docs:
            write_xml(trees)
    except FormatError:
        return False
    return True


# Tree IDs from a small pool across files: two files may define the same ID.
pool_documents = st.lists(
    xml_documents(max_library=1, max_trees=2, ids_from=st.sampled_from(["Main", "Grab", "Ünï"])),
    min_size=1, max_size=4)


@scaled(0.3)
@given(docs=pool_documents, as_json=st.lists(st.booleans(), min_size=4, max_size=4))
def test_ingest_twice_changes_nothing(word: WordMethod, docs: list[list[Tree]],
                                      as_json: list[bool]) -> None:
    """The same inputs twice: the second ingest finds every tree a duplicate and writes
    nothing (the store's revision does not move)."""
    from taskkb.kb import KnowledgeBase

    assume(_writable(docs))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "trees"
        folder.mkdir()
        n_trees = _write_files(folder, docs, as_json[: len(docs)])
        with KnowledgeBase(Path(tmp) / "kb.sqlite", methods={"word": word}) as kb:
            first = kb.ingest([str(folder)], jobs=0)
            assert first.rejected == []
            before = _snapshot(kb)
            second = kb.ingest([str(folder)], jobs=0)
            after = _snapshot(kb)
        assert (second.stored, second.updated, second.removed, second.reembedded) == (
            0, 0, 0, 0)
        assert second.duplicates == n_trees and second.rejected == []
        assert after == before  # same revision, tasks, sources and vector bytes
        assert first.stored + first.duplicates == n_trees


def _shared_ids(docs: list[list[Tree]]) -> bool:
    """Some tree ID is defined in two files."""
    seen: set[str] = set()
    for trees in docs:
        ids = {t.id for t in trees}
        if ids & seen:
            return True
        seen |= ids
    return False


@scaled(0.2)
@given(docs=pool_documents, as_json=st.lists(st.booleans(), min_size=4, max_size=4))
def test_ingest_file_by_file_twice_changes_nothing(word: WordMethod, docs: list[list[Tree]],
                                                   as_json: list[bool]) -> None:
    """Each file ingested on its own, then each again: nothing changes the second time, and
    the result is the all-at-once ingest's. Holds when no tree ID is defined in two files
    (see test_a_tree_id_defined_in_two_files_makes_the_order_matter for when it does not)."""
    from taskkb.kb import KnowledgeBase

    assume(_writable(docs) and not _shared_ids(docs))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "trees"
        folder.mkdir()
        _write_files(folder, docs, as_json[: len(docs)])
        files = sorted(str(p) for p in folder.iterdir())
        with KnowledgeBase(Path(tmp) / "one.sqlite", methods={"word": word}) as kb:
            for f in files:
                kb.ingest([f], jobs=0)
            before = _snapshot(kb)
            for f in files:
                again = kb.ingest([f], jobs=0)
                assert (again.stored, again.updated, again.removed, again.reembedded) == (
                    0, 0, 0, 0)
            after = _snapshot(kb)
        with KnowledgeBase(Path(tmp) / "all.sqlite", methods={"word": word}) as kb:
            kb.ingest([str(folder)], jobs=0)
            at_once = _snapshot(kb)
    assert after == before
    hashes = sorted((t[1], t[2], t[4]) for t in before[1])  # tree ID, hash, sources
    assert hashes == sorted((t[1], t[2], t[4]) for t in at_once[1])


def test_a_files_own_subtree_definition_wins_whatever_the_order(tmp_path: Path,
                                                                word: WordMethod) -> None:
    """Found by these properties: another file defining the same sub-tree ID re-linked a
    file's reference resolved within the file, and the knowledge base depended on the order
    of ingests. A file's own definition wins, as in BehaviorTree.CPP."""
    from taskkb.kb import KnowledgeBase

    a, b = tmp_path / "a.xml", tmp_path / "b.xml"
    main = Node(SEQ, "Sequence", children=(Node(SUB, "Grab", children=(
        Node(A, "OpenGripper"),)), Node(A, "Pick")))
    a.write_text(write_xml([Tree("Main", main), Tree("Grab", Node(A, "OpenGripper"))]))
    b.write_text(write_xml([Tree("Grab", Node(A, "CloseGripper"))]))
    with KnowledgeBase(tmp_path / "kb.sqlite", methods={"word": word}) as kb:
        kb.ingest([str(a)], jobs=0)
        kb.ingest([str(b)], jobs=0)
        again = kb.ingest([str(a)], jobs=0)
        stored = {t.content_hash for t in kb.store.find_tasks(tree_id="Main")}
    # What a.xml says (and BehaviorTree.CPP loads): Main uses a.xml's own Grab.
    assert stored == {Tree("Main", main).content_hash}
    assert again.updated == 0
