"""Transfer arithmetic for every linear method, including typed paths through roles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from taskkb.kb import KnowledgeBase
from taskkb.similarity import cosine_matrix
from taskkb.transfer import transfer
from taskkb.tree import Kind, Node, Tree

ROOT = Path(__file__).resolve().parents[1]


def act(name: str) -> Node:
    return Node(Kind.ACTION, name)


def cond(name: str) -> Node:
    return Node(Kind.CONDITION, name)


SOURCE = Tree("Door", Node(Kind.FALLBACK, "Fallback", children=(
    Node(Kind.SEQUENCE, "Sequence", children=(cond("IsDoorOpen"), act("PassThroughDoor"))),
    Node(Kind.DECORATOR, "RetryUntilSuccessful", ports={"num_attempts": "3"}, children=(
        Node(Kind.SEQUENCE, "Sequence", children=(act("GraspHandle"), act("PullDoor"))),)),
)))
NEW = Node(Kind.SEQUENCE, "Sequence", children=(act("PushButton"), act("WaitForDoor")))


@pytest.fixture(scope="module")
def kb(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("transfer") / "kb.sqlite"
    with KnowledgeBase(path) as base:
        base.ingest([str(ROOT / "corpus" / "train")], methods=("word", "typed"))
        replaced = SOURCE.replace("1/0", NEW)
        base.add(Tree("Replaced", replaced.root), methods=("word", "typed"))
        base.add(SOURCE, methods=("word", "typed"))
        yield base


@pytest.mark.parametrize("method", ["word", "typed"])
def test_replacement_under_fallback_and_decorator_is_exact(kb, method: str) -> None:
    result = transfer(kb, SOURCE, "1/0", NEW, method=method, k=3)
    assert result.exact
    assert result.cosine_to_replaced == pytest.approx(1.0, abs=1e-6)
    assert result.answers[0].tree == "Replaced"
    own = kb.store.ids_by_content_hash([SOURCE.content_hash])[SOURCE.content_hash]
    assert own not in [a.id for a in result.answers]
    # Independently: the estimate is the replaced tree's vector.
    h_rep = kb.method(method).embed([SOURCE.replace("1/0", NEW)]).vectors[0]
    assert cosine_matrix(result.estimate, h_rep)[0, 0] == pytest.approx(1.0, abs=1e-6)


def test_typed_reports_a_matrix_not_a_scalar_k_under_roles(kb) -> None:
    result = transfer(kb, SOURCE, "1/0", NEW, method="typed")
    assert result.factor is None and result.derived_factor is None and result.note
    plain = transfer(kb, SOURCE, "1/0", NEW, method="word")
    assert plain.derived_factor == pytest.approx(1 / (np.exp(-1 / 5) / 2))


def test_plain_factor_is_approximate(kb) -> None:
    rough = transfer(kb, SOURCE, "1/0", NEW, method="word", factor=6)
    assert not rough.exact and rough.cosine_to_replaced < 1 - 1e-6
