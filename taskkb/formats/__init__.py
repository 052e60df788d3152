"""Reading and writing behavior trees: BehaviorTree.CPP XML (v3 and v4) and canonical JSON.

The public API::

    read_file(path, limits=None) -> Document            # by extension, else sniffed
    read_text(text_or_bytes, source="<text>", fmt=None, base_dir=None, limits=None) -> Document
    write_xml(trees, main=None, canonical_ids=False) -> str   # BehaviorTree.CPP v4 XML
    write_json(trees, main=None) -> str                  # canonical JSON
    resolve_subtrees(trees, library=None, limits=None) -> Resolved

Importing this package is cheap: lxml is imported by the submodules, on first use.
Reading rules, limits and what is refused are documented in docs/formats.md.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from taskkb.errors import FormatError

if TYPE_CHECKING:
    from taskkb.formats.btcpp import Resolved
    from taskkb.tree import Tree

DEFAULT_MAX_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True, slots=True)
class FormatLimits:
    """Bounds every reader enforces; exceeding one is a :class:`FormatError`.

    Attributes:
        max_bytes: largest file (or text) accepted, in bytes.
        max_depth: deepest nesting accepted: XML elements counted from the document element,
            JSON nodes, and a tree's depth in nodes after sub-tree expansion. libxml2 itself
            refuses XML nested deeper than 255 elements, whatever this says.
        max_nodes: most elements in one file, and most nodes in one tree after sub-tree
            expansion.
        max_includes: most files read through ``<include>`` for one top-level file.
    """

    max_bytes: int = DEFAULT_MAX_BYTES
    max_depth: int = 256
    max_nodes: int = 100_000
    max_includes: int = 64

    def __post_init__(self) -> None:
        for name in ("max_bytes", "max_depth", "max_nodes", "max_includes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"FormatLimits.{name} must be a non-negative integer")


DEFAULT_LIMITS = FormatLimits()


@dataclass(frozen=True, slots=True)
class Document:
    """What one file yields.

    Attributes:
        trees: every ``<BehaviorTree>`` of the file (or every tree of a JSON file), in file
            order, with sub-tree references resolved within the file and its includes.
        main_tree_id: ``main_tree_to_execute``, else the only tree's ID, else ``None``.
        unresolved: IDs of ``SubTree`` references left as leaves (defined nowhere in reach).
        source: the file name (or the ``source`` given to :func:`read_text`).
        format: ``"btcpp-xml"`` or ``"json"``.
        version: the ``BTCPP_format`` attribute (3 or 4), ``None`` when absent.
        includes: files read through ``<include>``, resolved paths, in reading order.
        missing_includes: ``<include>`` paths that could not be followed (absent file, a ROS
            package, or text read without a base directory); their trees stay unresolved.
        included_trees: the trees those included files define (resolved likewise).
        warnings: what was odd but not fatal (a ``main_tree_to_execute`` naming no tree).
        has_subtrees: False when no tree of the file has a ``SubTree`` node (the reader
            knows it for free; ``True`` means "maybe").
    """

    trees: tuple[Tree, ...]
    main_tree_id: str | None
    unresolved: frozenset[str]
    source: str
    format: str = "btcpp-xml"
    version: int | None = None
    includes: tuple[str, ...] = ()
    missing_includes: tuple[str, ...] = ()
    included_trees: tuple[Tree, ...] = field(default=(), repr=False)
    warnings: tuple[str, ...] = ()
    has_subtrees: bool = True

    @property
    def main(self) -> Tree | None:
        """The main tree, when the file says (or implies) which one it is."""
        if self.main_tree_id is None:
            return None
        for t in (*self.trees, *self.included_trees):
            if t.id == self.main_tree_id:
                return t
        return None

    def tree(self, tree_id: str) -> Tree:
        """The file's tree with this ID (KeyError if absent)."""
        for t in self.trees:
            if t.id == tree_id:
                return t
        raise KeyError(tree_id)


def _limits(limits: FormatLimits | None) -> FormatLimits:
    return DEFAULT_LIMITS if limits is None else limits


def format_of(path: str | os.PathLike[str]) -> str | None:
    """``"xml"`` for a ``.xml`` name, ``"json"`` for ``.json`` (any case), else ``None``
    (sniff the content). As :attr:`pathlib.Path.suffix`: a name that is only ``.xml`` has
    no suffix."""
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    return "xml" if suffix == ".xml" else "json" if suffix == ".json" else None


def read_file(path: str | os.PathLike[str], limits: FormatLimits | None = None) -> Document:
    """Read a ``.xml`` (BehaviorTree.CPP) or ``.json`` (canonical) file; other names are
    sniffed. Raises :class:`FormatError` naming the file, the line and the reason."""
    from taskkb.formats import safexml

    lim = _limits(limits)
    p = Path(path)
    data = safexml.read_bounded(p, lim)
    return read_text(data, source=str(path), fmt=format_of(p), base_dir=p.parent, limits=lim)


def read_text(
    text: str | bytes,
    source: str = "<text>",
    fmt: str | None = None,
    base_dir: str | os.PathLike[str] | None = None,
    limits: FormatLimits | None = None,
) -> Document:
    """Read XML or JSON text. ``fmt`` is ``"xml"``, ``"json"`` or ``None`` (sniffed).

    ``<include path>`` is followed relative to ``base_dir``; without one, includes are
    listed in :attr:`Document.missing_includes` and not read.
    """
    lim = _limits(limits)
    if fmt is None:
        from taskkb.formats.safexml import check_bytes, sniff

        raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)
        check_bytes(raw, source, lim)
        if not raw.strip():
            raise FormatError("empty file", source)
        fmt = sniff(raw)
        if fmt is None:
            raise FormatError("neither XML nor JSON", source, 1)
    if fmt == "xml":
        from taskkb.formats.btcpp import read_btcpp

        return read_btcpp(text, source, base_dir=base_dir, limits=lim)
    if fmt == "json":
        from taskkb.formats.jsonfmt import read_json

        return read_json(text, source, limits=lim)
    raise ValueError(f"unknown format {fmt!r}: expected 'xml', 'json' or None")


def write_xml(
    trees: Tree | Iterable[Tree], main: str | None = None, canonical_ids: bool = False
) -> str:
    """BehaviorTree.CPP v4 XML for the trees (see :mod:`taskkb.formats.btcpp_writer`)."""
    from taskkb.formats.btcpp_writer import write_btcpp

    return write_btcpp(trees, main=main, canonical_ids=canonical_ids)


def write_json(trees: Tree | Iterable[Tree], main: str | None = None) -> str:
    """Canonical JSON for the trees (see :mod:`taskkb.formats.jsonfmt`)."""
    from taskkb.formats.jsonfmt import write_json as _write

    return _write(trees, main=main)


def resolve_subtrees(
    trees: Mapping[str, Tree] | Iterable[Tree],
    library: Mapping[str, Tree] | Iterable[Tree] | None = None,
    limits: FormatLimits | None = None,
) -> Resolved:
    """Link ``SubTree`` leaves to the trees of ``library`` by ID (pure; detects cycles).

    See :func:`taskkb.formats.btcpp.resolve_subtrees`.
    """
    from taskkb.formats.btcpp import resolve_subtrees as _resolve

    return _resolve(trees, library, limits=_limits(limits))


__all__ = [
    "DEFAULT_LIMITS",
    "Document",
    "FormatError",
    "FormatLimits",
    "format_of",
    "read_file",
    "read_text",
    "resolve_subtrees",
    "write_json",
    "write_xml",
]
