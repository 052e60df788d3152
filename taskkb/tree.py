"""The behavior-tree model: immutable nodes, trees, paths, canonical JSON and content hashes.

A :class:`Node` is a value: two nodes with the same kind, ID, name, ports and children are
equal and hash alike. Everything downstream (text, encoders, methods, store) reads trees only
through this module, whatever format they came from.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from json.encoder import encode_basestring as _quote  # type: ignore[attr-defined]
from typing import Any

CANONICAL_FORMAT = "taskkb-tree/1"


class Kind(StrEnum):
    """What a node does, as BehaviorTree.CPP classifies it.

    ``CONTROL`` is a control node whose semantics taskkb does not know (a custom tag with
    children, or a built-in such as ``Switch3`` or ``IfThenElse`` that is neither a sequence,
    a fallback nor a parallel node).
    """

    ACTION = "Action"
    CONDITION = "Condition"
    SEQUENCE = "Sequence"
    FALLBACK = "Fallback"
    PARALLEL = "Parallel"
    CONTROL = "Control"
    DECORATOR = "Decorator"
    SUBTREE = "SubTree"

    @property
    def is_leaf_kind(self) -> bool:
        """Actions and conditions: the execution nodes (:data:`LEAF_KINDS`)."""
        return self in LEAF_KINDS

    @property
    def is_composite(self) -> bool:
        """Control-flow nodes with any number of ordered children (:data:`COMPOSITE_KINDS`)."""
        return self in COMPOSITE_KINDS


# The two groups as sets, for hot loops that test many nodes (no property call).
LEAF_KINDS = frozenset({Kind.ACTION, Kind.CONDITION})
COMPOSITE_KINDS = frozenset({Kind.SEQUENCE, Kind.FALLBACK, Kind.PARALLEL, Kind.CONTROL})


class TreeError(ValueError):
    """A tree operation was asked something the tree cannot give (bad path, bad node)."""


Path = tuple[int, ...]


def parse_path(path: str | Path) -> Path:
    """``"1/0"`` -> ``(1, 0)``; ``""`` or ``"/"`` is the top node; tuples pass through."""
    if isinstance(path, tuple):
        return path
    text = path.strip().strip("/")
    if not text:
        return ()
    try:
        parts = tuple(int(p) for p in text.split("/"))
    except ValueError:
        raise TreeError(f"bad path {path!r}: expected child indices such as '1/0'") from None
    if any(p < 0 for p in parts):
        raise TreeError(f"bad path {path!r}: child indices are not negative")
    return parts


def format_path(path: Path) -> str:
    """``(1, 0)`` -> ``"1/0"``; the top node is ``""``."""
    return "/".join(str(i) for i in path)


@dataclass(frozen=True, slots=True)
class Node:
    """One behavior-tree node.

    Attributes:
        kind: what the node does.
        id: the node's ID or tag as written (``MoveBase``, ``RetryUntilSuccesful``); for a
            ``SUBTREE`` node, the ID of the tree it refers to.
        name: the ``name`` attribute, or ``None`` when absent.
        ports: the other attributes, as ``(key, value)`` pairs sorted by key.
        children: the ordered children. A resolved ``SUBTREE`` node has the referenced tree's
            top node as its only child; an unresolved one has none.
    """

    kind: Kind
    id: str
    name: str | None = None
    ports: tuple[tuple[str, str], ...] = ()
    children: tuple[Node, ...] = ()
    _hash: int = field(default=0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # On the ingest hot path: concrete-type checks first, the general cases after.
        kind = self.kind
        if type(kind) is not Kind:
            kind = Kind(kind)
            object.__setattr__(self, "kind", kind)
        ports = self.ports
        if type(ports) is not tuple:
            items = ports.items() if isinstance(ports, Mapping) else ports
            object.__setattr__(self, "ports", tuple(sorted(items)))
        elif len(ports) > 1 and list(ports) != sorted(ports):
            object.__setattr__(self, "ports", tuple(sorted(ports)))
        children = self.children
        if type(children) is not tuple:
            children = tuple(children)
            object.__setattr__(self, "children", children)
        if children:
            if kind in LEAF_KINDS:
                raise TreeError(f"{kind.value} node {self.id!r} cannot have children")
            if len(children) > 1 and kind is Kind.DECORATOR:
                raise TreeError(f"decorator {self.id!r} has {len(children)} children, not one")
            if len(children) > 1 and kind is Kind.SUBTREE:
                raise TreeError(f"sub-tree reference {self.id!r} has more than one child")

    def __hash__(self) -> int:
        h = self._hash
        if not h:  # computed on first use: most nodes are never hashed
            h = hash((self.kind, self.id, self.name, self.ports, self.children)) or 1
            object.__setattr__(self, "_hash", h)
        return h

    @property
    def is_leaf(self) -> bool:
        """True for a node without children (an execution node or an unresolved reference)."""
        return not self.children

    def port(self, key: str, default: str | None = None) -> str | None:
        """The value of one port attribute."""
        for k, v in self.ports:
            if k == key:
                return v
        return default

    @property
    def port_map(self) -> dict[str, str]:
        """The ports as a fresh dict."""
        return dict(self.ports)

    def with_children(self, children: tuple[Node, ...] | list[Node]) -> Node:
        """The same node over other children."""
        return Node(self.kind, self.id, self.name, self.ports, tuple(children))

    def walk(self, path: Path = ()) -> Iterator[tuple[Path, Node]]:
        """Every node below and including this one, pre-order, with its path from here."""
        stack: list[tuple[Path, Node]] = [(path, self)]
        while stack:
            p, node = stack.pop()
            yield p, node
            for i in range(len(node.children) - 1, -1, -1):
                stack.append(((*p, i), node.children[i]))

    def leaves(self) -> Iterator[Node]:
        """The leaves, left to right."""
        for _, node in self.walk():
            if node.is_leaf:
                yield node

    def size(self) -> int:
        """Number of nodes, this one included."""
        return sum(1 for _ in self.walk())

    def depth(self) -> int:
        """Number of levels; a lone leaf has depth 1."""
        best = 0
        for p, _ in self.walk():
            best = max(best, len(p) + 1)
        return best

    def to_dict(self) -> dict[str, Any]:
        """The canonical JSON-ready form (empty fields left out)."""
        out: dict[str, Any] = {"kind": self.kind.value, "id": self.id}
        if self.name is not None:
            out["name"] = self.name
        if self.ports:
            out["ports"] = dict(self.ports)
        if self.children:
            out["children"] = [c.to_dict() for c in self.children]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Node:
        """Inverse of :meth:`to_dict`; raises :class:`TreeError` on a malformed mapping."""
        if not isinstance(data, Mapping):  # a string or number where a node should be
            raise TreeError(f"bad node {data!r}: not an object")
        try:
            kind = Kind(data["kind"])
            node_id = data["id"]
        except (KeyError, ValueError, TypeError) as exc:
            raise TreeError(f"bad node {dict(data)!r}: {exc}") from None
        if not isinstance(node_id, str):
            raise TreeError(f"bad node id {node_id!r}")
        name = data.get("name")
        if name is not None and not isinstance(name, str):
            raise TreeError(f"name of {node_id!r} must be a string, not {name!r}")
        ports = data.get("ports") or {}
        if not isinstance(ports, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in ports.items()
        ):
            raise TreeError(f"ports of {node_id!r} must map strings to strings")
        children = data.get("children") or []
        if not isinstance(children, list):
            raise TreeError(f"children of {node_id!r} must be a list")
        # Iterative build would be needed only for absurd depths; readers bound depth.
        return cls(kind, node_id, name, ports, tuple(cls.from_dict(c) for c in children))


_new_object = object.__new__
_set_field = object.__setattr__


def built_node(
    kind: Kind,
    node_id: str,
    name: str | None,
    ports: tuple[tuple[str, str], ...],
    children: tuple[Node, ...],
) -> Node:
    """A :class:`Node` from parts a reader has already checked, without the checks.

    The caller guarantees what ``Node()`` would otherwise enforce: ``kind`` is a
    :class:`Kind`, ``ports`` a tuple of string pairs sorted by key, ``children`` a tuple of
    nodes that the kind allows. The ingest path builds every node this way.
    """
    node = _new_object(Node)
    _set_field(node, "kind", kind)
    _set_field(node, "id", node_id)
    _set_field(node, "name", name)
    _set_field(node, "ports", ports)
    _set_field(node, "children", children)
    _set_field(node, "_hash", 0)
    return node


_KIND_JSON = {k: f',"kind":"{k.value}"' for k in Kind}


def node_json(
    kind: Kind,
    node_id: str,
    name: str | None,
    ports: tuple[tuple[str, str], ...],
    children_json: list[str] | None,
) -> str:
    """The canonical JSON of one node from its fields and its children's canonical JSON.

    ``json.dumps(node.to_dict(), sort_keys=True, separators=(",", ":"), ensure_ascii=False)``,
    written directly (keys in sorted order: children, id, kind, name, ports). Raises
    TypeError for a field that is not a string, as json would not. A reader that builds a
    tree bottom-up calls this as it goes (:func:`built_tree`); :meth:`Tree.canonical_json`
    calls it for every node otherwise.
    """
    quote = _quote
    text = '{"id":' + quote(node_id) if not children_json else (
        '{"children":[' + ",".join(children_json) + '],"id":' + quote(node_id)
    )
    text += _KIND_JSON[kind]
    if name is not None:
        text += ',"name":' + quote(name)
    if ports:
        if len(ports) > 1 and len({k for k, _ in ports}) != len(ports):
            ports = tuple(sorted(dict(ports).items()))  # as dict() keeps them: last wins
        text += ',"ports":{' + ",".join([quote(k) + ":" + quote(v) for k, v in ports]) + "}"
    return text + "}"


def _node_json(node: Node) -> str:
    """:func:`node_json` of a node and, recursively, of its children."""
    kids = node.children
    return node_json(node.kind, node.id, node.name, node.ports,
                     [_node_json(c) for c in kids] if kids else None)


def _tree_json(tree_id: str, root_json: str) -> str:
    return f'{{"format":"{CANONICAL_FORMAT}","id":{_quote(tree_id)},"root":{root_json}}}'


@dataclass(frozen=True, slots=True)
class Tree:
    """A behavior tree: one ``<BehaviorTree>`` of a file, by its ID and its top node."""

    id: str
    root: Node
    # The canonical JSON, when the reader that built the tree wrote it on the way
    # (:func:`built_tree`); not part of the value.
    _json: str | None = field(default=None, init=False, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """The canonical form: ``{"format", "id", "root"}``."""
        return {"format": CANONICAL_FORMAT, "id": self.id, "root": self.root.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Tree:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(data, Mapping) or "root" not in data or "id" not in data:
            raise TreeError("a tree is an object with 'id' and 'root'")
        fmt = data.get("format", CANONICAL_FORMAT)
        if fmt != CANONICAL_FORMAT:
            raise TreeError(f"unknown tree format {fmt!r} (expected {CANONICAL_FORMAT!r})")
        if not isinstance(data["id"], str):
            raise TreeError("tree id must be a string")
        return cls(data["id"], Node.from_dict(data["root"]))

    def canonical_json(self) -> str:
        """Deterministic JSON: sorted keys, no insignificant white space, UTF-8 text.

        The same text as ``json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"),
        ensure_ascii=False)``, written without building the dicts first (a third of the
        time), or given by the reader that built the tree (:func:`built_tree`); a field that
        is not a string falls back to json itself.
        """
        if self._json is not None:
            return self._json
        try:
            return _tree_json(self.id, _node_json(self.root))
        except (TypeError, KeyError, AttributeError):
            return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"),
                              ensure_ascii=False)

    @property
    def content_hash(self) -> str:
        """SHA-256 (hex) of :meth:`canonical_json`: equal trees, equal hashes, in any process."""
        return hashlib.sha256(self.canonical_json().encode("utf-8")).hexdigest()

    def node_at(self, path: str | Path) -> Node:
        """The node at a path of child indices from the top node (``"1/0"``)."""
        parts = parse_path(path)
        node = self.root
        for depth, i in enumerate(parts):
            if i >= len(node.children):
                raise TreeError(
                    f"path {format_path(parts)!r}: node {format_path(parts[:depth]) or '(top)'}"
                    f" ({node.id}) has {len(node.children)} children, no child {i}"
                )
            node = node.children[i]
        return node

    def replace(self, path: str | Path, new: Node) -> Tree:
        """A new tree with the sub-tree at ``path`` replaced by ``new``."""
        parts = parse_path(path)
        self.node_at(parts)  # validates the path

        def rebuild(node: Node, rest: Path) -> Node:
            if not rest:
                return new
            i = rest[0]
            kids = list(node.children)
            kids[i] = rebuild(kids[i], rest[1:])
            return node.with_children(kids)

        return Tree(self.id, rebuild(self.root, parts))

    def find_subtree(self, subtree_id: str) -> list[Path]:
        """Paths of the ``SubTree`` nodes that refer to ``subtree_id``, pre-order."""
        return [
            p for p, n in self.root.walk() if n.kind is Kind.SUBTREE and n.id == subtree_id
        ]

    def walk(self) -> Iterator[tuple[Path, Node]]:
        """Every node with its path, pre-order."""
        return self.root.walk()


def built_tree(tree_id: str, root: Node, root_json: str) -> Tree:
    """A :class:`Tree` whose canonical JSON is already known: ``root_json`` must be
    :func:`node_json` of ``root`` (a reader writing it bottom-up as it builds the nodes,
    which costs less than a second walk). ``tree_id`` must be a string."""
    tree = Tree(tree_id, root)
    _set_field(tree, "_json", _tree_json(tree_id, root_json))
    return tree
