"""The words of a node: how an action's ID (and its name) becomes the phrase that is embedded.

Default rule (:data:`DEFAULT_RULE`):

1. Split the ID on CamelCase boundaries (``ComputePathToPose`` -> compute path to pose; an
   acronym stays whole: ``HTTPRequest`` -> http request), on ``_``, ``-``, ``.``, ``/``, ``:``
   and white space, and between letters and digits (``Spin3Times`` -> spin 3 times).
2. Lowercase every word; drop empty pieces and pieces of punctuation only.
3. Add the words of the ``name`` attribute when it is *informative*: not absent, not the ID
   again (same words), not a generated default (the ID or the node's tag followed by digits, as
   Groot writes ``MoveBase_1``; or a placeholder such as ``unnamed``). Name words already
   among the ID's words are not repeated.

The rule is a :class:`TextRule`; pass another to any method to change it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

from taskkb.tree import Node

NamePolicy = Literal["informative", "always", "never"]

_SEPARATORS = re.compile(r"[\s_\-./:\\,;|()\[\]{}'\"`]+")
# The same rule as _split_chunk, for ASCII text, in C: an acronym (capitals not followed by a
# lowercase letter), a capitalised or lowercase word, or a run of digits.
_ASCII_WORD = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|[0-9]+")
_PLACEHOLDER_NAMES = frozenset({"", "unnamed", "noname", "none", "null", "node", "default"})


def split_identifier(text: str, lowercase: bool = True) -> list[str]:
    """Split an identifier or phrase into words (CamelCase, snake, kebab, digits, spaces)."""
    return list(_split(text, lowercase))


@lru_cache(maxsize=65536)
def _split(text: str, lowercase: bool) -> tuple[str, ...]:
    """:func:`split_identifier`, remembered: an ingest splits the same IDs over and over
    (each node name that is new splits its node's ID again)."""
    words: list[str] = []
    for chunk in _SEPARATORS.split(text):
        if chunk:
            words.extend(_ASCII_WORD.findall(chunk) if chunk.isascii() else _split_chunk(chunk))
    return tuple([w.lower() for w in words] if lowercase else words)


def _split_chunk(chunk: str) -> list[str]:
    """Split one separator-free chunk at case and digit boundaries (Unicode-aware).

    A run of capitals is an acronym, except that its last capital starts the next word when a
    lowercase letter follows (``HTTPRequest`` -> ``HTTP``, ``Request``).
    """
    words: list[str] = []
    start = 0
    n = len(chunk)
    for i in range(1, n + 1):
        if i < n:
            prev, cur = chunk[i - 1], chunk[i]
            if not (prev.isalnum() and cur.isalnum()):
                boundary = prev.isalnum() != cur.isalnum()
            elif prev.isdigit() != cur.isdigit() or (prev.islower() and cur.isupper()):
                boundary = True
            else:
                boundary = (
                    prev.isupper() and cur.isupper() and i + 1 < n and chunk[i + 1].islower()
                )
            if not boundary:
                continue
        piece = chunk[start:i]
        start = i
        if any(c.isalnum() for c in piece):
            words.append(piece)
    return words


@dataclass(frozen=True, slots=True)
class TextRule:
    """How node words are made.

    Attributes:
        name_policy: ``"informative"`` (default) adds the name's words when the name says more
            than the ID; ``"always"`` adds them whenever present; ``"never"`` uses the ID only.
        lowercase: lowercase the words (GloVe 6B is a lowercase model).
    """

    name_policy: NamePolicy = "informative"
    lowercase: bool = True

    def words(self, node: Node) -> tuple[str, ...]:
        """The words of a node under this rule."""
        return _words(node.id, node.name, self.name_policy, self.lowercase)

    def phrase(self, node: Node) -> str:
        """The words joined by single spaces (what the sentence method encodes)."""
        return " ".join(self.words(node))


DEFAULT_RULE = TextRule()


def is_informative_name(node_id: str, name: str | None) -> bool:
    """True when ``name`` says more than the ID: not empty, not the ID, not a default."""
    if name is None:
        return False
    stripped = name.strip()
    if stripped.lower() in _PLACEHOLDER_NAMES:
        return False
    id_words = _split(node_id, True)
    name_words = _split(stripped, True)
    if not name_words or name_words == id_words:
        return False
    # Generated defaults: the ID followed by a number ("MoveBase_1", "MoveBase 2").
    return not (
        len(name_words) > len(id_words)
        and name_words[: len(id_words)] == id_words
        and all(w.isdigit() for w in name_words[len(id_words):])
    )


@lru_cache(maxsize=65536)
def _words(
    node_id: str, name: str | None, policy: NamePolicy, lowercase: bool
) -> tuple[str, ...]:
    words = list(_split(node_id, lowercase))
    if name is not None and (
        policy == "always" or (policy == "informative" and is_informative_name(node_id, name))
    ):
        seen = {w.lower() for w in words}
        for w in _split(name, lowercase):
            if w.lower() not in seen:
                words.append(w)
                seen.add(w.lower())
    return tuple(words)


# Lucene's English stop words (the list bm25s and Elasticsearch use): what a free-text query
# drops before it is matched or embedded. Short on purpose: "not", "no" are kept out of trees'
# words by nobody, but in a description they are noise as often as not.
STOP_WORDS = frozenset({
    "a", "an", "and", "are", "as", "at", "be", "but", "by", "for", "if", "in", "into", "is",
    "it", "no", "not", "of", "on", "or", "such", "that", "the", "their", "then", "there",
    "these", "they", "this", "to", "was", "will", "with",
})


def query_words(text: str) -> list[str]:
    """A free-text query's words: split as IDs are, lowercased, stop words dropped."""
    return [w for w in split_identifier(text) if w not in STOP_WORDS]
