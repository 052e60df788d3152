"""The action-text rule: how IDs and names become words."""

from __future__ import annotations

import pytest

from taskkb.text import DEFAULT_RULE, TextRule, is_informative_name, split_identifier
from taskkb.tree import Kind, Node


@pytest.mark.parametrize(
    ("ident", "words"),
    [
        ("ComputePathToPose", ["compute", "path", "to", "pose"]),
        ("HTTPRequest", ["http", "request"]),
        ("Pick April Tag Labeled Object", ["pick", "april", "tag", "labeled", "object"]),
        ("move_base", ["move", "base"]),
        ("go-to-goal", ["go", "to", "goal"]),
        ("Spin3Times", ["spin", "3", "times"]),
        ("setLEDColor", ["set", "led", "color"]),
        ("GraspBall", ["grasp", "ball"]),
        ("ÜberMöveÄpfel", ["über", "möve", "äpfel"]),
        ("  __weird--ID__ ", ["weird", "id"]),
        ("", []),
        ("!!!", []),
    ],
)
def test_split_identifier(ident: str, words: list[str]) -> None:
    assert split_identifier(ident) == words


def test_split_can_keep_case() -> None:
    assert split_identifier("GraspBall", lowercase=False) == ["Grasp", "Ball"]


@pytest.mark.parametrize(
    ("ident", "name", "informative"),
    [
        ("MoveBase", None, False),
        ("MoveBase", "MoveBase", False),
        ("MoveBase", "move_base", False),
        ("MoveBase", "MoveBase_1", False),
        ("MoveBase", "unnamed", False),
        ("MoveBase", "", False),
        ("MoveBase", "go_to_kitchen", True),
        ("MoveBase", "MoveBaseToDock", True),
    ],
)
def test_informative_name(ident: str, name: str | None, informative: bool) -> None:
    assert is_informative_name(ident, name) is informative


def test_default_rule_adds_informative_name_words_once() -> None:
    node = Node(Kind.ACTION, "MoveBase", name="move_base_to_dock")
    assert DEFAULT_RULE.words(node) == ("move", "base", "to", "dock")
    assert DEFAULT_RULE.words(Node(Kind.ACTION, "MoveBase", name="MoveBase_3")) == ("move", "base")


def test_rule_is_a_parameter() -> None:
    node = Node(Kind.ACTION, "MoveBase", name="MoveBase_3")
    assert TextRule(name_policy="always").words(node) == ("move", "base", "3")
    assert TextRule(name_policy="never").words(
        Node(Kind.ACTION, "MoveBase", name="go_to_kitchen")
    ) == ("move", "base")
    assert TextRule().phrase(Node(Kind.ACTION, "FillWater")) == "fill water"


def test_ascii_fast_path_splits_like_the_general_rule() -> None:
    import random
    import string

    from taskkb.text import _ASCII_WORD, _split_chunk

    rng = random.Random(0)
    pool = string.ascii_letters[:6] + "ABCDEF12" + string.digits + "!#%&*+<=>?@^~"
    for _ in range(20000):
        chunk = "".join(rng.choice(pool) for _ in range(rng.randint(1, 14)))
        assert _ASCII_WORD.findall(chunk) == _split_chunk(chunk), chunk
