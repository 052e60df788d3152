"""Analogy-based task transfer, the paper's Sec. IV-D: ``h = h_src - h_src_sub/k + h_tgt_sub/k``.

Replace a sub-tree of a source task by another sub-tree, estimate the embedding of the result
by vector arithmetic, and ask the knowledge base for the stored tasks nearest the estimate.

The factor ``k``. For a linear method (``word``, ``typed``) the source's vector is a weighted
sum over its leaves, and the sub-tree at a path enters it with the product, over its
ancestors, of each position's factor (``p(i)/m`` for the paper's AGG: the decay weight of the
position over the child count). With ``k = 1 / that product`` the estimate is exactly the
embedding of the replaced tree. The paper's plain factor (6 in its example: averaged by 2,
then by 3, without the decay) can be asked for instead. The sentence method has no such
arithmetic: the estimate falls back to embedding the replaced tree itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from taskkb.errors import TaskKBError
from taskkb.tree import Node, Path, Tree, TreeError, format_path, parse_path

if TYPE_CHECKING:
    import numpy as np

    from taskkb.kb import KnowledgeBase, Result


@dataclass(frozen=True)
class Transfer:
    """What a transfer found.

    Attributes:
        answers: the stored tasks nearest the estimate, best first (the source excluded).
        path: where the sub-tree was replaced (child indices from the top node).
        factor: the ``k`` used (derived, or given).
        derived_factor: the exact ``k`` for this position (``None`` for a non-linear method).
        exact: True when the estimate is the replaced tree's embedding by construction.
        sim_to_source: Eq. (4) between the estimate and the source.
        sim_to_replaced: Eq. (4) between the estimate and the replaced tree's embedding.
        cosine_to_replaced: their cosine.
        replaced: the source with the sub-tree replaced, built symbolically.
        estimate: the estimated vector.
        note: a remark for the user (the sentence method's fallback).
    """

    answers: list[Result]
    path: Path
    factor: float | None
    derived_factor: float | None
    exact: bool
    sim_to_source: float
    sim_to_replaced: float
    cosine_to_replaced: float
    replaced: Tree
    estimate: np.ndarray
    note: str | None = None

    def as_dict(self) -> dict:
        """JSON-ready: ``answers, factor, sim_to_source, sim_to_replaced, cosine_to_replaced``."""
        return {
            "answers": [
                {"rank": r.rank, "id": r.id, "tree": r.tree, "category": r.category,
                 "score": r.score}
                for r in self.answers
            ],
            "factor": self.factor,
            "derived_factor": self.derived_factor,
            "path": format_path(self.path),
            "exact": self.exact,
            "sim_to_source": self.sim_to_source,
            "sim_to_replaced": self.sim_to_replaced,
            "cosine_to_replaced": self.cosine_to_replaced,
            "note": self.note,
        }


def locate(tree: Tree, where: str) -> Path:
    """A path of child indices (``"1/0"``), or the first ``SubTree`` reference to an ID."""
    text = where.strip()
    if text.replace("/", "").isdigit() or text in ("", "/"):
        path = parse_path(text)
        try:
            tree.node_at(path)
        except TreeError as exc:
            raise TaskKBError(str(exc)) from None
        return path
    found = tree.find_subtree(text)
    if not found:
        raise TaskKBError(
            f"{where!r} is neither a path of child indices (such as 1/0) nor the ID of a "
            f"<SubTree> used in {tree.id!r}"
        )
    return found[0]


def plan(source: Tree, where: str, new: Tree | Node) -> tuple[Path, Node, Node, Tree]:
    """The path, the old sub-tree, the new one and the replaced tree."""
    path = locate(source, where)
    new_node = new.root if isinstance(new, Tree) else new
    return path, source.node_at(path), new_node, source.replace(path, new_node)


def transfer(
    kb: KnowledgeBase,
    source: Tree | int,
    where: str,
    new: Tree | int,
    *,
    method: str = "word",
    k: int = 10,
    factor: float | None = None,
) -> Transfer:
    """Replace the sub-tree at ``where`` of ``source`` by ``new`` in the vector space and ask
    the knowledge base for the nearest stored tasks.

    ``source`` and ``new`` are trees or stored task ids; ``factor`` overrides the derived k.
    """
    import numpy as np

    from taskkb.similarity import angular_from_cosine, cosine_matrix

    if factor is not None and factor <= 0:
        raise TaskKBError("the factor must be positive")
    source_id = source if isinstance(source, int) else None
    src_tree = kb.get(source).tree() if isinstance(source, int) else source
    new_tree = kb.get(new).tree() if isinstance(new, int) else new
    path, old_sub, new_sub, replaced = plan(src_tree, where, new_tree)
    m = kb.method(method)
    vectors = m.embed([src_tree, Tree("old", old_sub), Tree("new", new_sub), replaced]).vectors
    h_src, h_old, h_new, h_rep = (v.astype(np.float64) for v in vectors)
    note = None
    derived: float | None = None
    if getattr(m, "linear", False):
        scalar = not hasattr(m, "path_is_scalar") or m.path_is_scalar(src_tree, path)
        weight = m.path_weight(src_tree, path)  # type: ignore[attr-defined]
        derived = 1.0 / weight if scalar else None
        if factor is not None:
            used: float | None = float(factor)
            estimate = h_src - h_old / used + h_new / used
            exact = False
        elif scalar:
            used = derived
            estimate = h_src - h_old * weight + h_new * weight
            exact = True
        else:
            # A typed path through roles (Fallback, decorators...): the factor is a matrix.
            used = None
            estimate = (h_src - m.to_context(src_tree, path, h_old)  # type: ignore[attr-defined]
                        + m.to_context(src_tree, path, h_new))  # type: ignore[attr-defined]
            exact = True
            note = (f"the sub-tree enters the {method} vector through a matrix (its ancestors "
                    "have roles), not a scalar k: the exact matrix was used")
    else:
        used = None
        estimate = h_rep
        exact = True
        note = (f"the {method} method is not linear in the tree: no vector arithmetic holds, "
                "so the estimate is the embedding of the replaced tree")
    cos = cosine_matrix(np.vstack([estimate]), np.vstack([h_src, h_rep]))[0]
    ang = angular_from_cosine(cos)
    if source_id is None:
        own = kb.store.ids_by_content_hash([src_tree.content_hash])
        source_id = own.get(src_tree.content_hash)
    answers = kb.search_vector(estimate.astype(np.float32), k, method=method,
                               exclude=() if source_id is None else (source_id,))
    return Transfer(answers, path, used, derived, exact, float(ang[0]), float(ang[1]),
                    float(cos[1]), replaced, estimate, note)
