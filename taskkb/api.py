"""Stateless operations on tree files: pick a tree, embed it. The CLI and the knowledge base
call these; they hold no state of their own."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from taskkb.errors import TaskKBError
from taskkb.tree import Node, Tree

if TYPE_CHECKING:
    from taskkb.methods import EmbeddingBatch


def read_trees(path: str | Path) -> tuple[list[Tree], str | None]:
    """All trees of a file and the ID of its main tree (``None`` when the file names none)."""
    from taskkb.formats import read_file

    doc = read_file(path)
    return list(doc.trees), doc.main_tree_id


def pick_tree(path: str | Path, tree_id: str | None = None) -> Tree:
    """One tree of a file: ``tree_id`` if given, else the main tree, else the first."""
    trees, main = read_trees(path)
    if not trees:
        raise TaskKBError(f"{path}: no behavior tree in this file")
    wanted = tree_id or main
    if wanted is None:
        return trees[0]
    for tree in trees:
        if tree.id == wanted:
            return tree
    known = ", ".join(t.id for t in trees)
    raise TaskKBError(f"{path}: no tree with ID {wanted!r} (the file has: {known})")


def task_ref(text: str) -> int | None:
    """The stored-task id of ``id:N``, else None (the text names a file)."""
    if not text.startswith("id:"):
        return None
    try:
        value = int(text[3:])
    except ValueError:
        raise TaskKBError(f"{text!r}: a stored task is written id:N, N a number") from None
    if value < 1:
        raise TaskKBError(f"{text!r}: task ids start at 1")
    return value


def outline(node: Node, indent: str = "  ") -> list[str]:
    """A tree as indented lines: kind, ID and name, one node a line."""
    lines: list[str] = []
    stack: list[tuple[Node, int]] = [(node, 0)]
    while stack:
        current, depth = stack.pop()
        label = current.id if current.kind.value == current.id else (
            f"{current.kind.value} {current.id}")
        if current.name and current.name != current.id:
            label += f' "{current.name}"'
        if current.kind.value == "SubTree" and not current.children:
            label += " (unresolved)"
        lines.append(indent * depth + label)
        stack.extend((c, depth + 1) for c in reversed(current.children))
    return lines


def embed_trees(
    trees: Sequence[Tree], method: str = "word", model: str | None = None
) -> EmbeddingBatch:
    """Embed trees with a method by name (default models unless ``model`` is given)."""
    from taskkb.methods import get_method

    return get_method(method, model).embed(list(trees))
