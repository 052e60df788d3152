"""BehaviorTree.CPP v4 XML writer.

Output: ``<root BTCPP_format="4" main_tree_to_execute="...">``, one ``<BehaviorTree ID>`` per
tree given, then one per sub-tree the trees link to (each written once, as a ``<SubTree ID>``
reference plus its definition), then a ``<TreeNodesModel>`` declaring every custom ID so that
any reader (taskkb, Groot, BehaviorTree.CPP) gets the kinds back. Built-ins are written in
compact form (``<Sequence>``); a custom node is compact too when the model entry makes its
kind unambiguous, else explicit (``<Condition ID="...">``). Reading the output gives the same
trees again, hash for hash (see docs/formats.md for the few inputs that cannot be written).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from functools import lru_cache

from lxml import etree

from taskkb import catalog
from taskkb.errors import FormatError
from taskkb.formats.btcpp import classify_compact, classify_explicit, model_category, model_tag
from taskkb.tree import Kind, Node, Tree

SOURCE = "<write_xml>"
_NAME = re.compile(r"[^\W\d][\w.\-]*")
_RESERVED = catalog.STRUCTURAL_TAGS | frozenset(catalog.EXPLICIT_TAGS)


def _fail(reason: str) -> FormatError:
    return FormatError(reason, SOURCE)


@lru_cache(maxsize=4096)
def _is_name(text: str) -> bool:
    """An XML name, as a compact tag or an attribute: Python's word characters are more
    than XML's name characters (``µ``, ``²``, ``①`` are not), so lxml has the last word."""
    if not _NAME.fullmatch(text):
        return False
    try:
        etree.Element(text)
    except ValueError:
        return False
    return True


def canonicalize(tree: Tree) -> Tree:
    """The tree with v3 aliases spelled as BehaviorTree.CPP v4 IDs (``SequenceStar`` ->
    ``SequenceWithMemory``); sub-tree references keep their tree IDs."""

    def fix(node: Node) -> Node:
        kids = tuple(fix(c) for c in node.children)
        node_id = node.id if node.kind is Kind.SUBTREE else catalog.canonical_id(node.id)
        if node_id == node.id and kids == node.children:
            return node
        return Node(node.kind, node_id, node.name, node.ports, kids)

    return Tree(tree.id, fix(tree.root))


def _as_list(trees: Tree | Iterable[Tree]) -> list[Tree]:
    return [trees] if isinstance(trees, Tree) else list(trees)


def _bodies(trees: list[Tree]) -> list[tuple[str, Node]]:
    """Every ``<BehaviorTree>`` to write: the trees, then each linked sub-tree once."""
    bodies: dict[str, Node] = {}
    for t in trees:
        if t.id in bodies and bodies[t.id] != t.root:
            raise _fail(f"two different trees are called {t.id!r}")
        bodies[t.id] = t.root
    for t in trees:
        for _, node in t.walk():
            if node.kind is Kind.SUBTREE and node.children:
                child = node.children[0]
                if node.id in bodies and bodies[node.id] != child:
                    raise _fail(f"sub-tree {node.id!r} has two different definitions")
                bodies.setdefault(node.id, child)
    return list(bodies.items())


def _model(bodies: list[tuple[str, Node]]) -> dict[str, Kind]:
    """The ``<TreeNodesModel>`` entries: custom IDs used with one kind category only."""
    seen: dict[str, set[Kind]] = {}
    for _, root in bodies:
        for _, node in root.walk():
            if node.kind is Kind.SUBTREE or catalog.is_btcpp_builtin(node.id):
                continue
            seen.setdefault(node.id, set()).add(model_category(node.kind))
    return {
        node_id: next(iter(kinds))
        for node_id, kinds in seen.items()
        if len(kinds) == 1 and _is_name(node_id) and node_id not in _RESERVED
    }


def _set_attrs(el: etree._Element, node: Node) -> None:
    if node.name is not None:
        el.set("name", node.name)
    for key, value in node.ports:
        if key in ("ID", "name") or not _is_name(key):
            raise _fail(f"node {node.id!r}: port name {key!r} cannot be an XML attribute")
        el.set(key, value)


def _element(node: Node, model: dict[str, Kind], tree_ids: set[str]) -> etree._Element:
    """One node (not its linked sub-tree body) as an element."""
    kids = node.children
    if node.kind is Kind.SUBTREE:
        if not kids and node.id in tree_ids:
            raise _fail(f"unresolved sub-tree reference {node.id!r} would be linked, on reading,"
                        f" to the tree {node.id!r} written in the same file")
        el = etree.Element("SubTree")
        el.set("ID", node.id)
        _set_attrs(el, node)
        return el
    if node.kind.is_composite and not kids:
        raise _fail(f"control node {node.id!r} has no children (BehaviorTree.CPP needs one)")
    if node.kind is Kind.DECORATOR and len(kids) != 1:
        raise _fail(f"decorator {node.id!r} has {len(kids)} children, not one")
    compact = (
        _is_name(node.id)
        and node.id not in _RESERVED
        and classify_compact(node.id, bool(kids), model, tree_ids) is node.kind
    )
    if compact:
        el = etree.Element(node.id)
    else:
        tag = model_tag(node.kind)
        if classify_explicit(tag, node.id) is not node.kind:
            raise _fail(f"node {node.id!r} of kind {node.kind.value} cannot be written in"
                        " BehaviorTree.CPP XML (only known IDs are sequences, fallbacks or"
                        " parallels)")
        el = etree.Element(tag)
        el.set("ID", node.id)
    _set_attrs(el, node)
    for child in kids:
        el.append(_element(child, model, tree_ids))
    return el


def write_btcpp(
    trees: Tree | Iterable[Tree], main: str | None = None, *, canonical_ids: bool = False
) -> str:
    """BehaviorTree.CPP v4 XML text for the trees.

    ``main`` names the ``main_tree_to_execute`` (default: the only tree, if there is one).
    ``canonical_ids`` spells v3 aliases as v4 IDs, so BehaviorTree.CPP v4 can load them;
    without it every ID is written as it is, and reading the text back gives equal trees.
    Raises :class:`FormatError` for trees that XML cannot carry faithfully.
    """
    items = _as_list(trees)
    if not items:
        raise _fail("no tree to write")
    if canonical_ids:
        items = [canonicalize(t) for t in items]
    bodies = _bodies(items)
    tree_ids = {tree_id for tree_id, _ in bodies}
    if main is None and len(items) == 1:
        main = items[0].id
    if main is not None and main not in tree_ids:
        raise _fail(f"main tree {main!r} is not among the trees written")
    model = _model(bodies)
    root = etree.Element("root")
    root.set("BTCPP_format", "4")
    if main is not None:
        root.set("main_tree_to_execute", main)
    try:
        for tree_id, body in bodies:
            bt = etree.SubElement(root, "BehaviorTree")
            bt.set("ID", tree_id)
            bt.append(_element(body, model, tree_ids))
        if model:
            tnm = etree.SubElement(root, "TreeNodesModel")
            for node_id in sorted(model):
                etree.SubElement(tnm, model_tag(model[node_id])).set("ID", node_id)
    except ValueError as exc:  # lxml: a string XML cannot hold (control characters, ...)
        raise _fail(f"cannot write as XML: {exc}") from None
    etree.indent(root, space="  ")
    text = etree.tostring(root, encoding="unicode")
    return f'<?xml version="1.0" encoding="UTF-8"?>\n{text}\n'
