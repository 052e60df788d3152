"""A model's vocabulary as a sorted, memory-mapped table: word to row without a dict.

Building the ``word -> row`` dict of GloVe's 400,000 words took 0.09-0.2 s of every process
that embeds (an ingest, ``similar FILE``, a text query, the server's start). The table below
is written once to the cache directory, beside the plain-text vocabulary: every word of at
most :data:`WIDTH` UTF-8 bytes, sorted as bytes, with its row. A process maps it, checks its
digest, and looks words up by binary search (``np.searchsorted``, a batch at a time). The few
longer words (182 of GloVe's) are found in the full word list, read only when such a word is
asked for.

The file is a header line (format, word count, width, SHA-256 of the rest), then the table's
bytes. A file that does not match its header, or the model, is ignored (and written again).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

FORMAT = b"taskkb-sorted-vocabulary/1"
WIDTH = 24  # bytes of a word in the table; longer words are looked up in the word list
_HEADER_MAX = 256


def _dtype(width: int) -> np.dtype[np.void]:
    import numpy as np

    return np.dtype([("word", f"S{width}"), ("row", "<i4")])


def _in_table(raw: bytes, width: int = WIDTH) -> bool:
    """Whether a word (as UTF-8) can be a key of the table: numpy's ``S`` type pads with NUL
    bytes and ignores trailing ones, so a word holding one, or the empty word, is kept out."""
    return 0 < len(raw) <= width and b"\x00" not in raw


def _utf8(word: str) -> bytes:
    return word.encode("utf-8", "surrogatepass")


class SortedVocabulary:
    """``word -> row`` of a model by binary search in its sorted table.

    ``table`` holds ``(word, row)`` records sorted by word; ``all_words`` gives every word
    in row order (called at most once, for a word too long for the table, or for
    :meth:`words`).
    """

    def __init__(self, table: np.ndarray, count: int, all_words: Callable[[], list[str]],
                 width: int = WIDTH) -> None:
        self._keys = table["word"]
        self._rows = table["row"]
        self.count = count
        self.width = width
        self._all_words = all_words
        self._words: list[str] | None = None
        self._long: dict[str, int] | None = None

    def words(self) -> list[str]:
        """Every word, in row order."""
        if self._words is None:
            self._words = self._all_words()
        return self._words

    def _long_index(self) -> dict[str, int]:
        if self._long is None:
            self._long = {w: i for i, w in enumerate(self.words())
                          if not _in_table(_utf8(w), self.width)}
        return self._long

    def get_many(self, words: Sequence[str]) -> list[int | None]:
        """The row of each word, or None when it is not in the vocabulary."""
        import numpy as np

        out: list[int | None] = [None] * len(words)
        at: list[int] = []
        keys: list[bytes] = []
        for i, w in enumerate(words):
            raw = _utf8(w)
            if _in_table(raw, self.width):
                at.append(i)
                keys.append(raw)
            else:
                out[i] = self._long_index().get(w)
        if keys and len(self._keys):
            query = np.array(keys, dtype=f"S{self.width}")
            pos = np.minimum(np.searchsorted(self._keys, query), len(self._keys) - 1)
            found = self._keys[pos] == query
            rows = self._rows[pos]
            for j, i in enumerate(at):
                if found[j]:
                    out[i] = int(rows[j])
        return out

    def get(self, word: str) -> int | None:
        """The row of one word, or None."""
        return self.get_many([word])[0]


def build_table(words: Sequence[str], width: int = WIDTH) -> np.ndarray | None:
    """The sorted table of ``words`` (row ``i`` is ``words[i]``); None when two words are
    the same (a dict keeps the last row of a repeated word: no table is made for that)."""
    import numpy as np

    if len(set(words)) != len(words):
        return None
    raw = [(_utf8(w), i) for i, w in enumerate(words)]
    kept = [(b, i) for b, i in raw if _in_table(b, width)]
    table = np.empty(len(kept), dtype=_dtype(width))
    if kept:
        table["word"] = [b for b, _ in kept]
        table["row"] = [i for _, i in kept]
        table.sort(order="word", kind="stable")
    return table


def write_table(path: Path, table: np.ndarray, count: int, width: int = WIDTH) -> None:
    """Save the table for a vocabulary of ``count`` words (atomically); skipped when the
    cache directory cannot be written."""
    import hashlib  # (here: a query that only names the model loads no OpenSSL)

    from taskkb.encoders.identity import write_cache_file

    body = table.tobytes()
    digest = hashlib.sha256(body).hexdigest().encode("ascii")
    header = b"%s %d %d %d %s\n" % (FORMAT, count, len(table), width, digest)
    write_cache_file(path, [header, body], ".sorted-")


def read_table(path: Path, count: int, all_words: Callable[[], list[str]]
               ) -> SortedVocabulary | None:
    """The vocabulary of ``count`` words from its saved table (memory-mapped), or None when
    the file is absent, unreadable, or not exactly what :func:`write_table` wrote."""
    import hashlib

    import numpy as np

    try:
        with open(path, "rb") as fh:
            header = fh.readline(_HEADER_MAX)
        parts = header.split()
        if (not header.endswith(b"\n") or len(parts) != 5 or parts[0] != FORMAT
                or parts[1] != str(count).encode("ascii")):
            return None
        rows, width = int(parts[2]), int(parts[3])
        if not 0 < width <= 255 or not 0 <= rows <= count:
            return None
        dtype = _dtype(width)
        if os.path.getsize(path) != len(header) + rows * dtype.itemsize:
            return None
        table = (np.memmap(path, dtype=dtype, mode="r", offset=len(header), shape=(rows,))
                 if rows else np.empty(0, dtype=dtype))
        if hashlib.sha256(memoryview(table).cast("B")).hexdigest().encode("ascii") != parts[4]:
            return None
    except (OSError, ValueError):
        return None
    return SortedVocabulary(table, count, all_words, width)
