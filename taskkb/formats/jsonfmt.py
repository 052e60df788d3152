"""Canonical JSON: the form of :meth:`taskkb.tree.Tree.to_dict`, read and written.

A file holds one tree object (``{"format", "id", "root"}``), a list of them, or
``{"trees": [...], "main": "ID"}``. JSON is read as it is: ``SubTree`` nodes keep the
children they were written with (no linking), so ``read(write(trees))`` is exact.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from taskkb.errors import FormatError
from taskkb.formats import DEFAULT_LIMITS, Document, FormatLimits
from taskkb.formats.safexml import check_bytes, decode_strict
from taskkb.tree import Kind, Tree, TreeError

FILE_FORMAT = "taskkb-trees/1"


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _finite_float(text: str) -> float:
    """A JSON number as a float; one too large for a float (``1e999``) is refused, as
    Python would read it as infinity, which JSON cannot write back."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} is too large for a float")
    return value


def _check_shape(data: Any, source: str, limits: FormatLimits) -> None:
    """Node depth and count within limits, before the recursive Node.from_dict."""
    stack: list[tuple[Any, int]] = [(data, 0)]
    nodes = 0
    while stack:
        value, depth = stack.pop()
        if depth > 2 * limits.max_depth + 8:
            raise FormatError(f"JSON nested deeper than the limit of {limits.max_depth} nodes",
                              source)
        if isinstance(value, dict):
            if "kind" in value and "id" in value:
                nodes += 1
                if nodes > limits.max_nodes:
                    raise FormatError(f"more than {limits.max_nodes} nodes (the node limit)",
                                      source)
            stack.extend((v, depth + 1) for v in value.values())
        elif isinstance(value, list):
            stack.extend((v, depth + 1) for v in value)


def _tree(data: Any, source: str, limits: FormatLimits, where: str) -> Tree:
    try:
        tree = Tree.from_dict(data)
    except TreeError as exc:
        raise FormatError(f"{where}: {exc}", source) from None
    except RecursionError:
        raise FormatError(f"{where}: nested too deeply", source) from None
    if tree.root.depth() > limits.max_depth:
        raise FormatError(
            f"{where}: tree {tree.id!r} is deeper than the limit of {limits.max_depth} levels",
            source,
        )
    return tree


def _refuse_lone_surrogates(data: object, source: str) -> None:
    """A ``\\ud800`` escape makes a string that is not Unicode text: nothing downstream can
    encode it (hash, database), so the file is refused here."""
    stack = [data]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            try:
                item.encode("utf-8")
            except UnicodeEncodeError as exc:
                bad = f"\\u{ord(item[exc.start]):04x}"
                raise FormatError(f"a lone surrogate ({bad}) in a string: not Unicode text",
                                  source) from None
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


def read_json(
    text: str | bytes, source: str = "<text>", *, limits: FormatLimits = DEFAULT_LIMITS
) -> Document:
    """Read canonical JSON (one tree, a list of trees, or ``{"trees": [...]}``)."""
    if isinstance(text, str):
        raw = text.encode("utf-8", "surrogatepass")
        check_bytes(raw, source, limits)
        body = text
    else:
        raw = bytes(text)
        check_bytes(raw, source, limits)
        body = decode_strict(raw, "utf-8", "UTF-8", source)
    body = body.removeprefix("\ufeff")
    try:
        data = json.loads(body, parse_constant=_reject_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise FormatError(f"malformed JSON: {exc.msg}", source, exc.lineno) from None
    except ValueError as exc:
        raise FormatError(f"malformed JSON: {exc}", source) from None
    except RecursionError:
        raise FormatError("JSON nested too deeply", source) from None
    if "\\u" in body:  # only an escape can spell a lone surrogate in valid UTF-8 text
        _refuse_lone_surrogates(data, source)
    _check_shape(data, source, limits)
    main: str | None = None
    if isinstance(data, Mapping) and "trees" in data and "root" not in data:
        items = data["trees"]
        main = data.get("main")
        if data.get("format", FILE_FORMAT) != FILE_FORMAT:
            raise FormatError(f"unknown file format {data.get('format')!r}"
                              f" (expected {FILE_FORMAT!r})", source)
        if not isinstance(items, list):
            raise FormatError("'trees' must be a list of tree objects", source)
        if main is not None and not isinstance(main, str):
            raise FormatError("'main' must be a tree ID", source)
    elif isinstance(data, list):
        items = data
    elif isinstance(data, Mapping):
        items = [data]
    else:
        raise FormatError("expected a tree object, a list of trees or {\"trees\": [...]}",
                          source)
    trees = tuple(_tree(d, source, limits, f"tree {i}") for i, d in enumerate(items))
    if not trees:
        raise FormatError("no tree in the file", source)
    ids = [t.id for t in trees]
    dup = next((i for i in ids if ids.count(i) > 1), None)
    if dup is not None:
        raise FormatError(f"tree ID {dup!r} is defined twice", source)
    if main is None and len(trees) == 1:
        main = trees[0].id
    warnings: tuple[str, ...] = ()
    if main is not None and main not in ids:
        warnings = (f"main={main!r} names no tree of the file",)
        main = None
    unresolved = frozenset(
        n.id for t in trees for _, n in t.walk() if n.kind is Kind.SUBTREE and not n.children
    )
    return Document(trees=trees, main_tree_id=main, unresolved=unresolved, source=source,
                    format="json", warnings=warnings)


def write_json(trees: Tree | Iterable[Tree], main: str | None = None) -> str:
    """JSON text: a lone tree as its canonical object; several as ``{"trees", "main"}``."""
    items = [trees] if isinstance(trees, Tree) else list(trees)
    if not items:
        raise FormatError("no tree to write", "<write_json>")
    ids = [t.id for t in items]
    if main is not None and main not in ids:
        raise FormatError(f"main tree {main!r} is not among the trees written", "<write_json>")
    if len(items) == 1 and main in (None, items[0].id):
        data: Any = items[0].to_dict()
    else:
        data = {"format": FILE_FORMAT, "trees": [t.to_dict() for t in items]}
        if main is not None:
            data["main"] = main
    return json.dumps(data, sort_keys=True, indent=1, ensure_ascii=False) + "\n"
