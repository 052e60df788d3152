"""Stateless operations on tree files: pick a tree, embed it. The CLI and the knowledge base
call these; they hold no state of their own."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from taskkb.errors import TaskKBError
from taskkb.tree import Tree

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


def embed_trees(
    trees: Sequence[Tree], method: str = "word", model: str | None = None
) -> EmbeddingBatch:
    """Embed trees with a method by name (default models unless ``model`` is given)."""
    from taskkb.methods import get_method

    return get_method(method, model).embed(list(trees))
