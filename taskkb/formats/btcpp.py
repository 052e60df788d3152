"""BehaviorTree.CPP XML reader (v3 and v4; explicit and compact forms) and sub-tree linking.

Reading happens in three steps: every file of the include closure is parsed safely
(:mod:`taskkb.formats.safexml`) and its ``<BehaviorTree>``, ``<TreeNodesModel>`` and
``<include>`` elements collected; then each tree's elements become :class:`Node` values,
classified with :func:`classify_compact` / :func:`classify_explicit`; last,
:func:`resolve_subtrees` links ``SubTree`` references to the trees they name.
"""

from __future__ import annotations

import os
from collections.abc import Container, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from lxml import etree

from taskkb import catalog
from taskkb.errors import FormatError
from taskkb.formats import DEFAULT_LIMITS, Document, FormatLimits
from taskkb.formats.safexml import parse_xml, read_bounded
from taskkb.tree import (
    COMPOSITE_KINDS,
    LEAF_KINDS,
    Kind,
    Node,
    Tree,
    built_node,
    built_tree,
    node_json,
)

# Tags of <TreeNodesModel> entries and of explicit-form nodes, with the kind they give.
MODEL_TAGS: dict[str, Kind] = {
    "Action": Kind.ACTION,
    "Condition": Kind.CONDITION,
    "Control": Kind.CONTROL,
    "Decorator": Kind.DECORATOR,
    "SubTree": Kind.SUBTREE,
}
_MODEL_TAG_OF_KIND = {
    Kind.ACTION: "Action",
    Kind.CONDITION: "Condition",
    Kind.DECORATOR: "Decorator",
    Kind.SUBTREE: "SubTree",
}
FORMAT_VERSIONS = {"3": 3, "4": 4}


class SubtreeCycleError(FormatError):
    """Sub-tree references that lead back to a tree being expanded."""

    def __init__(
        self, cycle: tuple[str, ...], source: str | None = None, line: int | None = None
    ) -> None:
        self.cycle = cycle
        super().__init__(f"sub-tree cycle: {' -> '.join(cycle)}", source, line)


class Resolved(NamedTuple):
    """The result of :func:`resolve_subtrees`."""

    trees: tuple[Tree, ...]
    unresolved: frozenset[str]


def model_category(kind: Kind) -> Kind:
    """The kind a ``<TreeNodesModel>`` entry can state: composites are all ``CONTROL``."""
    return Kind.CONTROL if kind.is_composite else kind


def model_tag(kind: Kind) -> str:
    """The ``<TreeNodesModel>`` / explicit-form tag for a kind."""
    return _MODEL_TAG_OF_KIND.get(kind, "Control")


def classify_compact(
    node_id: str, has_children: bool, model: Mapping[str, Kind], tree_ids: Container[str]
) -> Kind:
    """The kind of a compact-form node ``<node_id .../>``.

    Order: a BehaviorTree.CPP built-in (or its v3 alias) is what the catalog says; else a
    ``<TreeNodesModel>`` entry (kept finer by the catalog when both agree it is a control
    node: Nav2's ``PipelineSequence`` stays a sequence); else a known non-built-in (Nav2,
    v3-only) when the shape fits its kind (a leaf ``BlackboardCheckString``, which
    BehaviorTree.CPP v4 does not know, is the file's own action); else a tree ID of the
    file (v3's "ID as element name" sub-tree call); else by shape: with children a
    ``CONTROL`` node, without an ``ACTION``. (The reader does not apply the tree-ID rule to
    a tree's own ID: ``<X/>`` inside ``<BehaviorTree ID="X">`` is taken for an action of the
    same name, not for endless recursion.)
    """
    known = catalog.lookup(node_id)
    if known is not None and known.builtin:
        return known.kind
    declared = model.get(node_id)
    if declared is not None:
        if known is not None and model_category(known.kind) == declared:
            return known.kind
        return declared
    if known is not None and known.kind.is_leaf_kind != has_children:
        return known.kind
    # Unknown, or a known non-built-in used in a shape its kind cannot have (BehaviorTree.CPP
    # v4 does not register it: it is the file's own node, as with any unknown ID).
    if not has_children and node_id in tree_ids:
        return Kind.SUBTREE
    return Kind.CONTROL if has_children else Kind.ACTION


def classify_explicit(tag: str, node_id: str) -> Kind:
    """The kind of an explicit-form node ``<tag ID="node_id">``.

    ``Action``, ``Condition``, ``Decorator`` and ``SubTree``/``SubTreePlus`` say it; a
    ``Control`` is what the catalog says when it knows a control node of that ID, else
    ``CONTROL``.
    """
    kind = catalog.EXPLICIT_TAGS[tag]
    if kind is not None:
        return kind
    known = catalog.lookup(node_id)
    if known is not None and known.kind.is_composite:
        return known.kind
    return Kind.CONTROL


# --------------------------------------------------------------------------------------
# Sub-tree linking


def _as_trees(trees: Mapping[str, Tree] | Iterable[Tree]) -> list[Tree]:
    if isinstance(trees, Mapping):
        return list(trees.values())
    if isinstance(trees, Tree):
        return [trees]
    return list(trees)


def _as_library(library: Mapping[str, Tree] | Iterable[Tree]) -> dict[str, Tree]:
    if isinstance(library, Mapping):
        return dict(library)
    return {t.id: t for t in _as_trees(library)}


@dataclass
class _Linker:
    library: Mapping[str, Tree]
    limits: FormatLimits
    source: str | None
    locate: Mapping[str, tuple[str, int | None]]
    memo: dict[str, tuple[Node, int, int, frozenset[str]]] = field(default_factory=dict)

    def fail(self, reason: str, tree_id: str) -> FormatError:
        src, line = self.locate.get(tree_id, (self.source, None))
        return FormatError(reason, src, line)

    def tree(self, tree_id: str, stack: tuple[str, ...]) -> tuple[Node, int, int, frozenset[str]]:
        """The linked root of library tree ``tree_id`` with (size, depth, unresolved)."""
        if tree_id in self.memo:
            return self.memo[tree_id]
        unresolved: set[str] = set()
        root, size, depth = self.node(self.library[tree_id].root, 1, (*stack, tree_id),
                                      unresolved)
        entry = (root, size, depth, frozenset(unresolved))
        self.memo[tree_id] = entry
        return entry

    def node(
        self, node: Node, level: int, stack: tuple[str, ...], unresolved: set[str]
    ) -> tuple[Node, int, int]:
        """(linked node, its size, its depth); ``level`` is this node's depth in the tree."""
        lim = self.limits
        if level > lim.max_depth:
            raise self.fail(
                f"tree {stack[0]!r} is deeper than the limit of {lim.max_depth} levels"
                " once its sub-trees are expanded",
                stack[0],
            )
        if node.kind is Kind.SUBTREE:
            if node.id in stack:
                cycle = (*stack[stack.index(node.id):], node.id)
                src, line = self.locate.get(cycle[0], (self.source, None))
                raise SubtreeCycleError(cycle, src, line)
            if node.id in self.library:
                root, size, depth, missing = self.tree(node.id, stack)
                unresolved.update(missing)
                if level + depth > lim.max_depth:
                    raise self.fail(
                        f"tree {stack[0]!r} is deeper than the limit of {lim.max_depth} levels"
                        f" once sub-tree {node.id!r} is expanded",
                        stack[0],
                    )
                return node.with_children((root,)), size + 1, depth + 1
            if not node.children:
                unresolved.add(node.id)
                return node, 1, 1
            stack = (*stack, node.id)
        kids: list[Node] = []
        size, depth = 1, 0
        for child in node.children:
            linked, s, d = self.node(child, level + 1, stack, unresolved)
            kids.append(linked)
            size += s
            depth = max(depth, d)
            if size > lim.max_nodes:
                raise self.fail(
                    f"tree {stack[0]!r} has more than {lim.max_nodes} nodes once its sub-trees"
                    " are expanded (the node limit)",
                    stack[0],
                )
        same = all(a is b for a, b in zip(kids, node.children, strict=True))
        return (node if same else node.with_children(kids)), size, depth + 1


def resolve_subtrees(
    trees: Mapping[str, Tree] | Iterable[Tree],
    library: Mapping[str, Tree] | Iterable[Tree] | None = None,
    *,
    limits: FormatLimits = DEFAULT_LIMITS,
    source: str | None = None,
    locate: Mapping[str, tuple[str, int | None]] | None = None,
) -> Resolved:
    """Link every ``SubTree`` leaf of ``trees`` whose ID ``library`` defines.

    A pure function: returns new trees, in the input order, and the IDs still unresolved.
    The linked ``SubTree`` node keeps its ID, name and ports (its remapping) and gets the
    referenced tree's top node, itself linked, as its only child. Already-linked ``SubTree``
    nodes are kept, their insides linked too. ``library`` defaults to ``trees`` themselves.
    Raises :class:`SubtreeCycleError` naming the cycle, or :class:`FormatError` when an
    expansion exceeds ``limits.max_depth`` / ``limits.max_nodes``; ``locate`` maps tree
    IDs to the (file, line) such errors name.
    """
    items = _as_trees(trees)
    lib = _as_library(items if library is None else library)
    linker = _Linker(lib, limits, source, locate or {})
    out: list[Tree] = []
    unresolved: set[str] = set()
    for t in items:
        root, _, _ = linker.node(t.root, 1, (t.id,), unresolved)
        out.append(t if root is t.root else Tree(t.id, root))
    return Resolved(tuple(out), frozenset(unresolved))


# --------------------------------------------------------------------------------------
# Reading


@dataclass
class _File:
    """One parsed file of the include closure."""

    source: str
    version: int | None
    main: str | None
    root_line: int | None
    trees: list[tuple[str, int | None, etree._Element]]  # (ID, line, <BehaviorTree>)
    model: dict[str, Kind]
    includes: list[str]  # resolved paths of included files, in order
    missing: list[str]
    chain: tuple[str, ...] = ()  # "file:line" of the <include> elements that led here


@dataclass
class _State:
    limits: FormatLimits
    files: dict[str, _File] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)  # post-order: includes before includers
    count: int = 0


def _err(reason: str, f_source: str, line: int | None, chain: tuple[str, ...]) -> FormatError:
    if chain:
        reason = f"{reason} (included from {chain[-1]})"
    return FormatError(reason, f_source, line)


def _collect(root: etree._Element, source: str, base_dir: str | None, state: _State,
             stack: tuple[str, ...], chain: tuple[str, ...]) -> _File:
    """Structure of one parsed file; reads its includes (recursively) into ``state``."""
    if not isinstance(root.tag, str) or root.tag != "root":
        tag = root.tag if isinstance(root.tag, str) else "?"
        raise _err(f"the document element is <{tag}>, not <root>: not a BehaviorTree.CPP file",
                   source, root.sourceline, chain)
    fmt_attr = root.get("BTCPP_format")
    version: int | None = None
    if fmt_attr is not None:
        version = FORMAT_VERSIONS.get(fmt_attr.strip())
        if version is None:
            raise _err(f"BTCPP_format={fmt_attr!r} is not supported (3 or 4)", source,
                       root.sourceline, chain)
    main = root.get("main_tree_to_execute")
    f = _File(source, version, main.strip() if main is not None else None, root.sourceline,
              [], {}, [], [], chain)
    generated = 0
    for el in root:
        if not isinstance(el.tag, str):
            continue
        if el.tag == "BehaviorTree":
            tree_id = el.get("ID")
            if tree_id is None:
                tree_id = f"BehaviorTree_{generated}"  # BehaviorTree.CPP's name for it
                generated += 1
            f.trees.append((tree_id, el.sourceline, el))
        elif el.tag == "TreeNodesModel":
            for entry in el:
                if not isinstance(entry.tag, str) or entry.tag not in MODEL_TAGS:
                    continue
                entry_id = entry.get("ID")
                if entry_id:
                    f.model[entry_id] = MODEL_TAGS[entry.tag]
        elif el.tag == "include":
            _include(el, f, base_dir, state, stack, chain)
    return f


def _include(el: etree._Element, f: _File, base_dir: str | None, state: _State,
             stack: tuple[str, ...], chain: tuple[str, ...]) -> None:
    where = f"{f.source}:{el.sourceline}"
    path_attr = el.get("path")
    if not path_attr:
        raise _err("<include> without a path attribute", f.source, el.sourceline, chain)
    if el.get("ros_pkg"):
        f.missing.append(f"{path_attr} (in ROS package {el.get('ros_pkg')!r}: not searched)")
        return
    target = Path(path_attr)
    if not target.is_absolute():
        if base_dir is None:
            f.missing.append(f"{path_attr} (text read without a base directory)")
            return
        target = Path(base_dir) / target
    resolved = os.path.normpath(os.path.abspath(target))
    if resolved in stack:
        cycle = " -> ".join((*stack[stack.index(resolved):], resolved))
        raise _err(f"include cycle: {cycle}", f.source, el.sourceline, chain)
    if resolved in state.files:  # already read (a diamond, not a cycle)
        f.includes.append(resolved)
        return
    if not os.path.lexists(resolved):
        f.missing.append(f"{path_attr} (no such file)")
        return
    state.count += 1
    if state.count > state.limits.max_includes:
        raise _err(f"more than {state.limits.max_includes} included files (the include limit)",
                   f.source, el.sourceline, chain)
    sub_chain = (*chain, where)
    try:
        sub_root = parse_xml(read_bounded(resolved, state.limits), resolved, state.limits)
    except FormatError as exc:
        raise _err(exc.reason, exc.source or resolved, exc.line, sub_chain) from None
    sub = _collect(sub_root, resolved, os.path.dirname(resolved), state, (*stack, resolved),
                   sub_chain)
    state.files[resolved] = sub
    state.order.append(resolved)
    f.includes.append(resolved)


_EXPLICIT_TAGS = catalog.EXPLICIT_TAGS
_ACTION, _SUBTREE, _DECORATOR = Kind.ACTION, Kind.SUBTREE, Kind.DECORATOR

# Leaves already built, shared by every file this process reads: (kind, or None for the
# explicit form; tag; the attributes as written) -> (node, its canonical JSON). A leaf's node
# follows from these alone (a SubTree leaf, whose kind depends on the tree it is in, is never
# kept), and nodes are values, so sharing one between trees is safe. Bounded: the first
# LEAF_MEMO_SIZE distinct leaves are kept (about 0.9 kB each), and no more.
_LEAVES: dict[tuple, tuple[Node, str]] = {}
LEAF_MEMO_SIZE = 16384
# Kinds of compact-form tags in files without a <TreeNodesModel>, shared by those files:
# then a kind follows from (tag, has children, whether the tag is a tree ID of the file)
# alone (classify_compact). Files with a model keep a cache of their own.
_KINDS_WITHOUT_MODEL: dict[tuple[str, bool, bool], Kind] = {}
KINDS_CACHE_SIZE = 4096


@dataclass
class _Builder:
    """Turns the ``<BehaviorTree>`` elements of one file into nodes, checking each one.

    On the ingest hot path: one pass over each element's attributes, kinds cached per
    (tag, has children) for the file, leaves remembered across files (:data:`_LEAVES`),
    nodes made with :func:`built_node` once checked, and each node's canonical JSON written
    as it is built (the tree is given it: :func:`built_tree`).
    """

    model: Mapping[str, Kind]
    tree_ids: Container[str]
    source: str
    chain: tuple[str, ...]
    tree_id: str = ""
    has_refs: bool = False  # a SubTree node was built: the trees need linking
    kinds: dict[tuple[str, bool, bool], Kind] = field(default_factory=dict)
    json: list[str] = field(default_factory=list)  # canonical JSON of the nodes just built

    def __post_init__(self) -> None:
        if not self.model:
            if len(_KINDS_WITHOUT_MODEL) >= KINDS_CACHE_SIZE:
                _KINDS_WITHOUT_MODEL.clear()
            self.kinds = _KINDS_WITHOUT_MODEL

    def err(self, reason: str, line: int | None) -> FormatError:
        return _err(reason, self.source, line, self.chain)

    def node(self, el: etree._Element, tag: str) -> Node:
        """The node of element ``el`` (whose tag is ``tag``); its canonical JSON is appended
        to :attr:`json`."""
        if len(el):
            # (Comments and processing instructions are removed by the parser; the filter
            # is for anything else that is not an element.)
            kids: list[etree._Element] = []
            tags: list[str] = []
            for c in el:
                t = c.tag
                if t.__class__ is str:
                    kids.append(c)
                    tags.append(t)
            n = len(kids)
        else:
            n = 0
        explicit = tag in _EXPLICIT_TAGS
        if not explicit:  # first, as before: a namespaced or structural tag is the error
            kind = (self.kinds.get((tag, n > 0, tag in self.tree_ids))
                    or self._classify(el, tag, n > 0))
        items = el.items()
        if not n:
            key = (None if explicit else kind, tag, *items)
            known = _LEAVES.get(key)
            if known is not None:
                self.json.append(known[1])
                return known[0]
        node_id: str | None = None
        name: str | None = None
        ports: list[tuple[str, str]] = []
        for item in items:
            attr = item[0]
            if attr == "ID":
                node_id = item[1]
            elif attr == "name":
                name = item[1]
            elif attr[0] == "{":
                raise self.err(f"namespaced attribute {attr!r} on <{tag}>", el.sourceline)
            else:
                ports.append(item)
        if explicit:
            if not node_id:
                raise self.err(f"<{tag}> without an ID attribute", el.sourceline)
            kind = classify_explicit(tag, node_id)
        else:
            node_id = tag
            if kind is _SUBTREE and tag == self.tree_id and tag not in self.model:
                kind = _ACTION  # <X/> inside the tree X: an action, not recursion
        if len(ports) > 1:
            ports.sort()
        port_tuple = tuple(ports)
        if n:
            if kind in LEAF_KINDS:
                raise self.err(
                    f"{kind.value.lower()} {node_id!r} cannot have children (it has {n})",
                    el.sourceline,
                )
            if kind is _SUBTREE:
                raise self.err(f"sub-tree reference {node_id!r} cannot have children",
                               el.sourceline)
            if n != 1 and kind is _DECORATOR:
                raise self.err(
                    f"decorator {node_id!r} must have exactly one child (it has {n})",
                    el.sourceline,
                )
            out = self.json
            mark = len(out)
            children = tuple(map(self.node, kids, tags))
            kids_json = out[mark:]
            del out[mark:]
            out.append(node_json(kind, node_id, name, port_tuple, kids_json))
            return built_node(kind, node_id, name, port_tuple, children)
        if kind is _DECORATOR:
            raise self.err(
                f"decorator {node_id!r} must have exactly one child (it has 0)",
                el.sourceline,
            )
        if kind in COMPOSITE_KINDS:
            raise self.err(f"control node {node_id!r} has no children", el.sourceline)
        leaf = built_node(kind, node_id, name, port_tuple, ())
        text = node_json(kind, node_id, name, port_tuple, None)
        self.json.append(text)
        if kind is _SUBTREE:
            self.has_refs = True
        elif key[0] is not _SUBTREE and len(_LEAVES) < LEAF_MEMO_SIZE:
            _LEAVES[key] = (leaf, text)  # (not a <X/> inside tree X: the key's kind is its own)
        return leaf

    def _classify(self, el: etree._Element, tag: str, has_children: bool) -> Kind:
        """The kind of a compact-form tag, checked and classified once per file (once per
        process for files without a model)."""
        if tag[0] == "{":
            raise self.err(f"namespaced element <{tag}> is not a behavior-tree node",
                           el.sourceline)
        if tag in catalog.STRUCTURAL_TAGS:
            raise self.err(f"<{tag}> cannot appear inside a tree", el.sourceline)
        kind = classify_compact(tag, has_children, self.model, self.tree_ids)
        self.kinds[(tag, has_children, tag in self.tree_ids)] = kind
        return kind

    def tree(self, tree_id: str, line: int | None, el: etree._Element) -> Tree:
        kids = [c for c in el if isinstance(c.tag, str)]
        if len(kids) != 1:
            raise self.err(
                f"<BehaviorTree ID={tree_id!r}> must have exactly one child node"
                f" (it has {len(kids)})",
                line,
            )
        self.tree_id = tree_id
        out = self.json
        out.clear()
        root = self.node(kids[0], kids[0].tag)
        return built_tree(tree_id, root, out.pop())


def read_btcpp(
    text: str | bytes,
    source: str = "<text>",
    *,
    base_dir: str | os.PathLike[str] | None = None,
    limits: FormatLimits = DEFAULT_LIMITS,
) -> Document:
    """Read one BehaviorTree.CPP XML text (and the files it includes) into a Document."""
    state = _State(limits)
    root = parse_xml(text, source, limits)
    base = os.fspath(base_dir) if base_dir is not None else None
    top_key = source  # the include-cycle key of the file itself (a path only when it matters)
    if base is not None and root.find("include") is not None:
        top_key = os.path.normpath(os.path.abspath(source))
    top = _collect(root, source, base, state, (top_key,), ())
    if not top.trees:
        raise FormatError("no <BehaviorTree> in the file", source, top.root_line)

    # The closure: included files first, the top file last (its model entries win).
    files = [state.files[k] for k in state.order]
    model: dict[str, Kind] = {}
    for f in (*files, top):
        model.update(f.model)
    where: dict[str, tuple[str, int | None]] = {}
    for f in (*files, top):
        for tree_id, line, _ in f.trees:
            if tree_id in where:
                first = "{}:{}".format(*where[tree_id])
                raise FormatError(f"tree ID {tree_id!r} is defined twice (first at {first})",
                                  f.source, line)
            where[tree_id] = (f.source, line)

    included: list[Tree] = []
    has_refs = False
    for f in files:
        builder = _Builder(model, where, f.source, f.chain)
        included.extend(builder.tree(*t) for t in f.trees)
        has_refs |= builder.has_refs
    top_builder = _Builder(model, where, source, ())
    own = [top_builder.tree(*t) for t in top.trees]
    has_refs |= top_builder.has_refs

    warnings: list[str] = []
    main: str | None
    if top.main is not None and top.main in where:
        main = top.main
    else:
        main = own[0].id if len(own) == 1 else None
        if top.main is not None:
            warnings.append(
                f"line {top.root_line}: main_tree_to_execute={top.main!r} names no"
                f" <BehaviorTree>; main tree taken to be {main!r}"
            )

    if has_refs:
        library = {t.id: t for t in (*included, *own)}
        linked = resolve_subtrees(own, library, limits=limits, source=source, locate=where)
        linked_inc = resolve_subtrees(included, library, limits=limits, source=source,
                                      locate=where)
    else:  # nothing to link (most files): the trees are final as built
        linked = Resolved(tuple(own), frozenset())
        linked_inc = Resolved(tuple(included), frozenset())
    missing = tuple(m for f in (top, *files) for m in f.missing)
    return Document(
        trees=linked.trees,
        main_tree_id=main,
        unresolved=linked.unresolved,
        source=source,
        format="btcpp-xml",
        version=top.version,
        includes=tuple(state.order),
        missing_includes=missing,
        included_trees=linked_inc.trees,
        warnings=tuple(warnings),
        has_subtrees=has_refs,
    )


def read_btcpp_file(path: str | os.PathLike[str], limits: FormatLimits = DEFAULT_LIMITS
                    ) -> Document:
    """Read one BehaviorTree.CPP XML file; includes are read relative to its folder."""
    data = read_bounded(path, limits)
    return read_btcpp(data, str(path), base_dir=Path(path).parent, limits=limits)
