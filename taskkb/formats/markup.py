"""A linear scan of BehaviorTree.CPP markup for what the parsed tree does not keep: its
comments, and where each ``<BehaviorTree>`` element is in the file's text.

The lexical index reads comments with it (:mod:`taskkb.fields`), and ``taskkb show`` a
task's own element out of the one stored copy of its file.
"""

from __future__ import annotations

import html
import re
from functools import lru_cache
from typing import NamedTuple

_ID_ATTR = re.compile(r"""(?:^|\s)ID\s*=\s*(?:"([^"<]*)"|'([^'<]*)')""")
_TREE_TAG = "<BehaviorTree"


class Markup(NamedTuple):
    """What :func:`scan_markup` finds: ``comments`` by tree ID (None: outside every tree),
    the number of ``trees``, and each tree's ``(start, end)`` offsets (the first element of
    an ID, when a file repeats one)."""

    comments: dict[str | None, list[str]]
    trees: int
    spans: dict[str, tuple[int, int]]


@lru_cache(maxsize=8)  # the trees of one file are read one after another, from one text
def scanned(xml: str) -> Markup:
    """:func:`scan_markup`, remembered for the last few texts (do not mutate the answer)."""
    return scan_markup(xml)


def tree_element(xml: str, tree_id: str) -> str | None:
    """The text of the ``<BehaviorTree ID="tree_id">`` element of a file, as written
    (comments and layout kept), or None when the file has no such element."""
    span = scanned(xml).spans.get(tree_id)
    return None if span is None else xml[span[0] : span[1]]


def scan_markup(xml: str) -> Markup:
    """A file's comments, by the ID of the ``<BehaviorTree>`` that holds them and under
    ``None`` those outside every tree (the file's own); how many trees it has; and where
    each tree's element is in the text.

    One pass over the markup, linear in the text whatever it holds (no backtracking: a file
    is untrusted): comments, processing instructions and CDATA sections are skipped as
    wholes, so a tree or a comment inside one of them does not count, and an unclosed one
    ends the scan. IDs are unescaped as XML does (``C&amp;D`` is the tree ``C&D``).
    """
    out: dict[str | None, list[str]] = {}
    trees = 0
    current: str | None = None  # the ID of the tree being read, None outside every tree
    spans: dict[str, tuple[int, int]] = {}
    start = 0  # where the element of the tree being read begins
    pos, n = 0, len(xml)
    while True:
        at = xml.find("<", pos)
        if at < 0 or at + 1 >= n:
            break
        if xml.startswith("<!--", at):
            end = xml.find("-->", at + 4)
            if end < 0:
                break
            out.setdefault(current, []).append(xml[at + 4 : end])
            pos = end + 3
        elif xml.startswith("<?", at):
            end = xml.find("?>", at + 2)
            pos = n if end < 0 else end + 2
        elif xml.startswith("<![CDATA[", at):
            end = xml.find("]]>", at + 9)
            pos = n if end < 0 else end + 3
        elif xml.startswith(_TREE_TAG, at) and (
                at + len(_TREE_TAG) < n and xml[at + len(_TREE_TAG)] in " \t\r\n/>"):
            end = _tag_end(xml, at)
            if end < 0:
                break
            trees += 1
            head = xml[at + len(_TREE_TAG) : end]
            ident = _ID_ATTR.search(head)
            raw = (ident.group(1) if ident.group(1) is not None else ident.group(2)
                   ) if ident else ""
            if head.rstrip().endswith("/"):  # <BehaviorTree .../> holds nothing
                spans.setdefault(html.unescape(raw), (at, end + 1))
            else:
                current, start = html.unescape(raw), at
            pos = end + 1
        elif xml.startswith("</BehaviorTree", at):
            close = xml.find(">", at + 14)
            if current is not None and close >= 0:
                spans.setdefault(current, (start, close + 1))
            current = None
            pos = at + 14
        else:
            pos = at + 1
    return Markup(out, trees, spans)


def _tag_end(xml: str, at: int) -> int:
    """The index of the ``>`` that ends the start tag at ``at`` (a ``>`` inside a quoted
    value skipped), or -1. Linear: each kind of character is looked for forward only, each
    search remembered until it is passed."""
    pos = at + 1
    found = {'"': -2, "'": -2, ">": -2}  # next known position of each, -2: not looked yet
    while True:
        for c in found:
            if found[c] != -1 and found[c] < pos:
                found[c] = xml.find(c, pos)
        gt = found[">"]
        if gt < 0:
            return -1
        quotes = [found[q] for q in "\"'" if 0 <= found[q] < gt]
        if not quotes:
            return gt
        q = min(quotes)
        close = xml.find(xml[q], q + 1)
        if close < 0:
            return -1
        pos = close + 1
