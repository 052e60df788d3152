"""Differential test: every corpus file BehaviorTree.CPP loads, taskkb reads, with the same trees.

The oracle is BehaviorTree.CPP v4 itself (behaviortreepy): each file of ../shared/corpora (every
sub-corpus) is given to ``BehaviorTreeFactory.register_behavior_tree_from_text`` as its bytes,
from the file's folder (so that ``<include>`` paths resolve as they would for
``register_behavior_tree_from_file``). That is BehaviorTree.CPP's whole reading of a file:
tinyxml2's parse, the includes, and ``VerifyXML``'s checks of every node. Node IDs it does not
know are registered, as BehaviorTree.CPP asks for them, as actions, or as decorators when it
says the node has children; Python cannot register a control node, so a file that needs an
unknown control node is one BehaviorTree.CPP does not load here (counted by reason).

For each file BehaviorTree.CPP loads:

* taskkb reads it (no FormatError);
* the tree IDs are the same: those BehaviorTree.CPP registered, and those of taskkb's
  ``Document.trees`` and ``included_trees``;
* where BehaviorTree.CPP can also build a tree (``create_tree``: its sub-trees all defined,
  its custom nodes without ports, since Python-registered nodes declare none), the tree it
  built, as its own ``FileLogger2`` writes it out (``WriteTreeToXML``), has the same node
  structure as taskkb's: the same node IDs, instance names and children, sub-trees expanded.

Files taskkb reads and BehaviorTree.CPP does not are listed by reason, each reason checked
against the file (docs/formats.md, "Reading what BehaviorTree.CPP reads").
"""

from __future__ import annotations

import os
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from taskkb import catalog
from taskkb.errors import FormatError
from taskkb.formats import Document, read_file
from taskkb.tree import Kind, Node

bt = pytest.importorskip("behaviortreepy")

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"

pytestmark = pytest.mark.shared

_UNKNOWN = re.compile(r"(?:Node not recognized|Unknown node type): (.+)$")
_HAS_CHILDREN = re.compile(r"The node '(.+)' must not have any child")
_ONE_CHILD = re.compile(r"The node '(.+)' must have exactly 1 child")
_XML_NAME = re.compile(r"[A-Za-z_:][\w.:-]*")
MAX_TRIES = 400  # registrations per file; each try registers at least one more ID


@dataclass
class BtOutcome:
    """What BehaviorTree.CPP made of one file."""

    trees: list[str] | None = None  # registered tree IDs; None when it refused the file
    error: str = ""
    registered: dict[str, str] = field(default_factory=dict)  # ID -> "action" | "decorator"
    built: dict[str, str] = field(default_factory=dict)  # tree ID -> WriteTreeToXML text
    unbuilt: dict[str, str] = field(default_factory=dict)  # tree ID -> create_tree's error
    stripped: set[str] = field(default_factory=set)  # built with custom nodes' ports removed

    @property
    def loaded(self) -> bool:
        """BehaviorTree.CPP read the file and registered at least one tree from it (a file
        with no ``<BehaviorTree>``, a node palette, registers nothing: it is no tree to
        load, and taskkb refuses it as such)."""
        return bool(self.trees)


@dataclass
class Outcome:
    path: Path
    bt: BtOutcome
    taskkb: Document | FormatError


def corpus_files() -> list[Path]:
    if not CORPORA.is_dir():
        pytest.skip(f"corpora not found at {CORPORA}")
    return sorted(p for p in CORPORA.rglob("*") if p.is_file() and p.name != "README.md")


def _factory(registered: dict[str, str]) -> bt.BehaviorTreeFactory:
    factory = bt.BehaviorTreeFactory()
    for node_id, kind in registered.items():
        if kind == "action":
            factory.register_simple_action(node_id, lambda node: bt.NodeStatus.SUCCESS)
        else:
            factory.register_simple_decorator(node_id, lambda status, node: status)
    return factory


def _tree_xml(factory: bt.BehaviorTreeFactory, tree_id: str, log: Path) -> str:
    """The tree BehaviorTree.CPP builds, as its FileLogger2 writes it (WriteTreeToXML)."""
    tree = factory.create_tree(tree_id)
    logger = bt.FileLogger(tree, str(log))
    logger.flush()
    del logger, tree
    data = log.read_bytes()
    start = data.index(b"<root")
    end = data.index(b"</root>", start) + len(b"</root>")
    return data[start:end].decode("utf-8")


def _without_custom_ports(data: bytes, registered: dict[str, str]) -> bytes:
    """The file with the attributes of the nodes registered here (all but ``ID`` and
    ``name``) removed: Python-registered nodes declare no ports, so BehaviorTree.CPP builds
    such a tree only without them. Only attributes go; lxml's parse (of the file as taskkb's
    pre-pass leaves it, comments dropped) serves for that, the structure is BehaviorTree.CPP's."""
    from lxml import etree

    from taskkb.formats.safexml import escape_lt_in_attributes, relax_comments

    parser = etree.XMLParser(resolve_entities=False, no_network=True, remove_comments=True)
    root = etree.fromstring(escape_lt_in_attributes(relax_comments(data)), parser)
    for el in root.iter():
        if not isinstance(el.tag, str) or el.tag == "TreeNodesModel":
            continue
        node_id = el.get("ID") if el.tag in catalog.EXPLICIT_TAGS else el.tag
        if node_id in registered:
            for key in [k for k in el.attrib if k not in ("ID", "name")]:
                del el.attrib[key]
    return etree.tostring(root)


def btcpp_load(path: Path, log: Path) -> BtOutcome:
    """Load ``path`` in BehaviorTree.CPP, registering the unknown node IDs it names."""
    out = BtOutcome()
    data = path.read_bytes()
    for _ in range(MAX_TRIES):
        factory = _factory(out.registered)
        try:
            factory.register_behavior_tree_from_text(data)
        except Exception as exc:  # BehaviorTree.CPP raises RuntimeError (and others) here
            message = str(exc)
            m = _UNKNOWN.search(message)
            if m and m.group(1) not in out.registered:
                out.registered[m.group(1)] = "action"
                continue
            m = _HAS_CHILDREN.search(message)
            if m and out.registered.get(m.group(1)) == "action":
                out.registered[m.group(1)] = "decorator"
                continue
            out.error = message
            return out
        out.trees = sorted(factory.registered_behavior_trees())
        stripped: bt.BehaviorTreeFactory | None = None
        for tree_id in out.trees:
            try:
                out.built[tree_id] = _tree_xml(factory, tree_id, log)
            except Exception as exc:
                if "is found in the XML" not in str(exc):  # not a port of a custom node
                    out.unbuilt[tree_id] = str(exc)
                    continue
                if stripped is None:
                    stripped = _factory(out.registered)
                    stripped.register_behavior_tree_from_text(
                        _without_custom_ports(data, out.registered))
                try:
                    out.built[tree_id] = _tree_xml(stripped, tree_id, log)
                    out.stripped.add(tree_id)
                except Exception as exc2:
                    out.unbuilt[tree_id] = str(exc2)
        return out
    out.error = f"more than {MAX_TRIES} unknown node IDs"
    return out


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> list[Outcome]:
    log = tmp_path_factory.mktemp("btlog") / "tree.btlog"
    here = os.getcwd()
    results: list[Outcome] = []
    try:
        for path in corpus_files():
            os.chdir(path.parent)  # <include path="..."> relative to the file, as from a file
            oracle = btcpp_load(path, log)
            try:
                ours: Document | FormatError = read_file(path)
            except FormatError as exc:
                ours = exc
            results.append(Outcome(path, oracle, ours))
    finally:
        os.chdir(here)
    return results


# ------------------------------------------------------------------------- structure


def _bt_structure(xml: str, tree_id: str) -> tuple | None:
    """(ID, name, children) of the tree BehaviorTree.CPP built, sub-trees expanded; None when
    what BehaviorTree.CPP wrote is not XML."""
    from lxml import etree  # BehaviorTree.CPP's own output: well-formed, no DTD

    try:
        root = etree.fromstring(xml.encode("utf-8"))
    except etree.XMLSyntaxError:
        return None  # BehaviorTree.CPP writes a node ID that is not an XML name as a tag
    by_path = {el.get("_fullpath", ""): el for el in root.iter("BehaviorTree")}

    def node(el: etree._Element) -> tuple:
        if el.tag == "SubTree":
            body = by_path[el.get("_fullpath", "")]
            [top] = [c for c in body if isinstance(c.tag, str)]
            return (el.get("ID"), None, (node(top),))
        kids = tuple(node(c) for c in el if isinstance(c.tag, str))
        return (el.tag, el.get("name"), kids)

    [top] = [c for c in by_path[""] if isinstance(c.tag, str)]
    assert by_path[""].get("ID") == tree_id
    return node(top)


def _taskkb_structure(n: Node) -> tuple:
    """The same view of a taskkb node: BehaviorTree.CPP names a node by its ID when the
    file gives no name, and spells v3 aliases by their v4 IDs."""
    kids = tuple(_taskkb_structure(c) for c in n.children)
    if n.kind is Kind.SUBTREE:
        return (n.id, None, kids)
    return (n.id, n.name if n.name is not None else n.id, kids)


def _taskkb_trees(doc: Document) -> dict[str, Node]:
    return {t.id: t.root for t in (*doc.trees, *doc.included_trees)}


# ------------------------------------------------------------------------- reasons


def why_btcpp_refuses(o: Outcome) -> str:
    """A reason, checked against the file and taskkb's reading of it, why BehaviorTree.CPP
    does not load a file taskkb reads; ``"unexplained: ..."`` otherwise."""
    assert isinstance(o.taskkb, Document)
    doc, msg = o.taskkb, o.bt.error
    nodes = [n for t in (*doc.trees, *doc.included_trees) for _, n in t.walk()]
    m = _ONE_CHILD.search(msg)
    if m and o.bt.registered.get(m.group(1)) == "decorator":
        node_id = m.group(1)
        ours = [n for n in nodes if n.id == node_id]
        if ours and all(n.kind.is_composite for n in ours):
            known = catalog.lookup(node_id)
            if known is not None and not catalog.is_btcpp_builtin(node_id):
                return "a v3-only or Nav2 control node, not registered in BehaviorTree.CPP v4"
            return "a custom control node (Python cannot register one)"
    if "XML_ERROR_FILE_NOT_FOUND" in msg and doc.missing_includes:
        return "an <include>d file is absent (taskkb reads the rest, lists it as missing)"
    m = re.search(r"The attribute \[ID\] of tag <(BehaviorTree|SubTree)> must not use the name"
                  r" of a (built-in|registered) [Nn]ode", msg)
    if m:
        tree_ids = {t.id for t in (*doc.trees, *doc.included_trees)}
        calls = {n.id for n in nodes if n.kind is Kind.SUBTREE and n.id in o.bt.registered}
        if calls & tree_ids:
            # registered here because BehaviorTree.CPP v4 named it an unknown node
            return ("a tree called by its ID as an element name (v3's compact sub-tree call),"
                    " an unknown node to BehaviorTree.CPP v4")
        if any(catalog.is_btcpp_builtin(i) for i in tree_ids) or any(
                n.kind is Kind.SUBTREE and catalog.is_btcpp_builtin(n.id) for n in nodes):
            return "a <BehaviorTree> or <SubTree> ID is the name of a built-in node"
        if set(o.bt.registered) & tree_ids:
            return "a node and a tree share an ID (an action named like a tree)"
    return f"unexplained: {msg}"


# ------------------------------------------------------------------------- tests


def test_every_file_btcpp_loads_taskkb_reads_with_the_same_tree_ids(
    outcomes: list[Outcome],
) -> None:
    loaded = [o for o in outcomes if o.bt.loaded]
    assert len(loaded) > 500, "BehaviorTree.CPP should load most corpus files"
    refused = [f"{o.taskkb}" for o in loaded if isinstance(o.taskkb, FormatError)]
    assert refused == [], "BehaviorTree.CPP loads, taskkb refuses:\n" + "\n".join(refused)
    different = []
    for o in loaded:
        assert isinstance(o.taskkb, Document)
        ours = sorted(_taskkb_trees(o.taskkb))
        if ours != o.bt.trees:
            different.append(f"{o.path}: BehaviorTree.CPP {o.bt.trees}, taskkb {ours}")
    assert different == []


def test_the_same_structure_where_btcpp_builds_the_tree(outcomes: list[Outcome]) -> None:
    compared = unwritable = 0
    mismatches = []
    for o in outcomes:
        if not o.bt.loaded or not isinstance(o.taskkb, Document):
            continue
        ours = _taskkb_trees(o.taskkb)
        for tree_id, xml in o.bt.built.items():
            theirs = _bt_structure(xml, tree_id)
            if theirs is None:
                # only when a node ID is not an XML name (BehaviorTree.CPP writes it as a tag)
                assert any(not _XML_NAME.fullmatch(n.id) for n in _walk({0: ours[tree_id]}))
                unwritable += 1
                continue
            if _taskkb_structure(ours[tree_id]) != theirs:
                mismatches.append(f"{o.path}: {tree_id}")
            compared += 1
    assert mismatches == []
    assert compared > 700 and unwritable < 20, (compared, unwritable)


def test_files_taskkb_reads_beyond_btcpp_are_explained(outcomes: list[Outcome]) -> None:
    extra = [o for o in outcomes if not o.bt.loaded and isinstance(o.taskkb, Document)]
    reasons = Counter(why_btcpp_refuses(o) for o in extra)
    unexplained = [r for r in reasons if r.startswith("unexplained")]
    assert unexplained == []


def test_counts(outcomes: list[Outcome], capsys: pytest.CaptureFixture[str]) -> None:
    """The figures docs/formats.md reports (printed with ``-s``)."""
    files = len(outcomes)
    bt_loads = sum(o.bt.loaded for o in outcomes)
    reads = sum(isinstance(o.taskkb, Document) for o in outcomes)
    both = sum(o.bt.loaded and isinstance(o.taskkb, Document) for o in outcomes)
    trees = sum(len(o.bt.trees or ()) for o in outcomes if isinstance(o.taskkb, Document))
    built = sum(len(o.bt.built) for o in outcomes if isinstance(o.taskkb, Document))
    stripped = sum(len(o.bt.stripped) for o in outcomes if isinstance(o.taskkb, Document))
    extra = Counter(why_btcpp_refuses(o) for o in outcomes
                    if not o.bt.loaded and isinstance(o.taskkb, Document))
    neither = sum(not o.bt.loaded and isinstance(o.taskkb, FormatError) for o in outcomes)
    palettes = sum(o.bt.trees == [] for o in outcomes)
    unbuilt = Counter(_unbuilt_reason(m) for o in outcomes if o.bt.loaded
                      for m in o.bt.unbuilt.values())
    with capsys.disabled():
        print(f"\nfiles {files}, BehaviorTree.CPP loads {bt_loads}, taskkb reads {reads},"
              f" both {both}, neither {neither} (of which {palettes} hold no <BehaviorTree>:"
              f" BehaviorTree.CPP registers nothing from them); trees of the files both read"
              f" {trees},"
              f" built by BehaviorTree.CPP and compared {built} ({stripped} of them with the"
              " custom nodes' ports removed)")
        for reason, count in extra.most_common():
            print(f"  taskkb only: {count} x {reason}")
        for reason, count in unbuilt.most_common():
            print(f"  not built: {count} x {reason}")
    assert both == bt_loads  # BehaviorTree.CPP loads => taskkb reads
    assert reads == both + sum(extra.values())


def _unbuilt_reason(message: str) -> str:
    if "is found in the XML" in message:
        return "a custom node has ports (Python-registered nodes declare none)"
    if "Can't find a tree with name" in message:
        return "a sub-tree is defined nowhere in reach"
    return re.sub(r"\d+", "N", message)[:100]


def _walk(trees: dict[object, Node]) -> Iterator[Node]:
    for root in trees.values():
        stack = [root]
        while stack:
            n = stack.pop()
            yield n
            stack.extend(n.children)
