"""The lexical index's files: a main file and a delta file beside it, each magic, a JSON
head, the vocabulary's bytes and the arrays, written atomically and read mapped."""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from taskkb.index import _atomic_write
from taskkb.lexical.segments import Vocabulary, _held, _Segment
from taskkb.versions import FIELDS_VERSION

if TYPE_CHECKING:
    from taskkb.lexical.index import LexicalIndex

MANIFEST_VERSION = 5  # 3: raw counts and tf by segment, a delta file beside the main one;
#                      4: where each row's postings are (a query by id reads its row);
#                      5: each array starts at a multiple of ALIGN bytes
_MAGIC = b"TASKKB-LEXICAL-5\n"
ALIGN = 8
"""Each array of a file starts at a multiple of this many bytes, so that the mapped arrays
are aligned for their types (the compiled kernel of :mod:`taskkb.lexical.kernel` reads them
as C arrays)."""


@dataclass(frozen=True)
class LexicalManifest:
    """What a lexical index file holds, checked against the store on open."""

    revision: int
    count: int
    terms: int
    postings: int
    fields_version: int = FIELDS_VERSION
    version: int = MANIFEST_VERSION


DELTA_SUFFIX = ".delta"
_DELTA_MAGIC = b"TASKKB-LEXDELT-2\n"


def delta_path(path: Path) -> Path:
    """The delta file beside a lexical index file."""
    return path.with_name(path.name + DELTA_SUFFIX)


def _vocab_blob(vocab: Sequence[str]) -> tuple[bytes, np.ndarray]:
    """The terms' UTF-8 bytes one after another, and where each starts (term i is
    ``blob[offsets[i]:offsets[i + 1]]``)."""
    if isinstance(vocab, list) and vocab:
        # One join and one encode, the boundaries found by numpy (when no term holds the
        # separator, as none of the analysed terms does).
        joined = "\n".join(vocab)
        if joined.count("\n") == len(vocab) - 1:
            raw = joined.encode("utf-8")
            cuts = np.flatnonzero(np.frombuffer(raw, dtype=np.uint8) == 10)
            offsets = np.empty(len(vocab) + 1, dtype="<i8")
            offsets[0] = 0
            offsets[1:-1] = cuts - np.arange(len(cuts))
            offsets[-1] = len(raw) - len(cuts)
            return raw.replace(b"\n", b""), offsets
    terms = [t.encode("utf-8") for t in vocab]
    offsets = np.zeros(len(terms) + 1, dtype="<i8")
    offsets[1:] = np.cumsum(np.fromiter((len(t) for t in terms), dtype=np.int64,
                                        count=len(terms)))
    return b"".join(terms), offsets


def _write(path: Path, magic: bytes, head: dict[str, Any], blob: bytes,
           arrays: Sequence[tuple[Any, str]]) -> None:
    """Magic, head (JSON), vocabulary bytes and arrays as one file, written atomically."""
    arrays = [np.asarray(a, dtype=t) for a, t in arrays]
    head = {**head, "vocab_bytes": len(blob), "lengths": [len(a) for a in arrays]}
    raw = json.dumps(head).encode()
    parts: list[bytes | memoryview] = [magic, np.array([len(raw)], dtype="<i8").tobytes(),
                                       raw, blob]
    at = sum(len(p) for p in parts)
    for a in arrays:
        pad = -at % ALIGN
        if pad:
            parts.append(bytes(pad))
        # Written as it is (a view, not a copy: little-endian already on the machines
        # this runs on, else converted above).
        parts.append(memoryview(np.ascontiguousarray(a)).cast("B"))
        at += pad + a.nbytes
    _atomic_write(path, parts)


def _read(path: Path, magic: bytes, dtypes: Sequence[str]
          ) -> tuple[dict[str, Any], memoryview, list[np.ndarray]]:
    """What :func:`_write` wrote (the file mapped); ValueError when anything is off."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            raw = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        if not raw[: len(magic)] == magic:
            raise ValueError("not a taskkb lexical index file")
        at = len(magic)
        (head_len,) = np.frombuffer(raw[at : at + 8], dtype="<i8")
        at += 8
        head = json.loads(raw[at : at + int(head_len)])
        at += int(head_len)
        vocab_bytes = int(head["vocab_bytes"])
        if vocab_bytes < 0 or at + vocab_bytes > len(raw):
            raise ValueError("truncated")
        blob = memoryview(raw)[at : at + vocab_bytes]
        at += vocab_bytes
        arrays = []
        for dtype, n in zip(dtypes, head["lengths"], strict=True):
            at += -at % ALIGN
            size = np.dtype(dtype).itemsize * int(n)
            if int(n) < 0 or at + size > len(raw):
                raise ValueError("truncated")
            arrays.append(np.frombuffer(raw, dtype=dtype, count=int(n), offset=at))
            at += size
        bytes(blob).decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"lexical index {path}: vocabulary is not UTF-8") from None
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ValueError(f"unreadable lexical index {path}: {exc}") from None
    return head, blob, arrays


def _segment_ok(ids: np.ndarray, indptr: np.ndarray, rows: np.ndarray, counts: np.ndarray,
                offsets: np.ndarray, vocab_bytes: int, small: bool = False) -> bool:
    """Cheap checks of everything a query indexes with, so that a damaged file is rebuilt
    rather than answered from (or crashed on); ``small``: a delta's, whose counts are
    checked too (a main file's are not read by a query)."""
    return not (
        (len(offsets) == 0 or int(offsets[0]) != 0 or int(offsets[-1]) != vocab_bytes)
        or (len(offsets) > 1 and bool(np.any(np.diff(offsets) < 0)))
        or len(indptr) != len(offsets) or int(indptr[0]) != 0
        or (len(indptr) > 1 and bool(np.any(np.diff(indptr) <= 0)))
        or int(indptr[-1]) != len(rows) or len(counts) != len(rows)
        or (len(ids) > 1 and bool(np.any(np.diff(ids) <= 0)))
        # One pass: as uint32 a negative row is above any row count.
        or (len(rows) and int(np.asarray(rows, "<i4").view("<u4").max()) >= len(ids))
        or (small and len(counts) and not bool(np.all(counts > 0))))


_MAIN_TYPES = ("<i8", "<i8", "<i4", "<f4", "<f4", "<f8", "<i8", "<i8", "<i4", "<i8")
# ids indptr rows counts tf norm offsets, then by row: starts, positions (int32 or int64)


def _save_main(path: Path, main: _Segment, revision: int, by_row: bool,
               norm: np.ndarray | None) -> None:
    blob, offsets = _vocab_blob(main.vocab)
    manifest = LexicalManifest(revision, len(main.ids), len(main.vocab), main.postings)
    starts, positions = main.by_row() if by_row else (np.zeros(0, np.int64),
                                                       np.zeros(0, np.int32))
    narrow = positions.dtype == np.int32
    _write(path, _MAGIC, {"manifest": asdict(manifest), "generation": main.generation},
           blob, [(main.ids, "<i8"), (main.indptr, "<i8"), (main.rows, "<i4"),
                  (main.counts, "<f4"), (main.tf, "<f4"),
                  (norm if norm is not None else np.zeros(0), "<f8"), (offsets, "<i8"),
                  (starts, "<i8"), (positions if narrow else np.zeros(0), "<i4"),
                  (np.zeros(0) if narrow else positions, "<i8")])
    main.revision = revision


def _load_main(path: Path) -> tuple[_Segment, np.ndarray | None]:
    head, blob, arrays = _read(path, _MAGIC, _MAIN_TYPES)
    ids, indptr, rows, counts, tf, norm, offsets, starts, narrow, wide = arrays
    positions = narrow if len(narrow) else wide
    try:
        manifest = LexicalManifest(**head["manifest"])
        generation = str(head["generation"])
    except (TypeError, KeyError):
        raise ValueError(f"unreadable lexical index {path}: no manifest") from None
    if (manifest.fields_version != FIELDS_VERSION or manifest.version != MANIFEST_VERSION
            or not _segment_ok(ids, indptr, rows, counts, offsets, len(blob))
            or len(ids) != manifest.count or len(offsets) != manifest.terms + 1
            or len(rows) != manifest.postings or len(tf) != len(rows)
            or len(norm) not in (0, len(ids))
            or (len(starts) and (len(starts) != len(ids) + 1 or len(positions) != len(rows)
                                 or int(starts[0]) != 0 or int(starts[-1]) != len(rows)
                                 or bool(np.any(np.diff(starts) < 0))))):
        raise ValueError(f"lexical index {path}: inconsistent ({manifest})")
    # rows, counts and tf stay views of the mapped file: a query reads only its terms'
    # postings from disk.
    main = _Segment(ids.astype(np.int64), Vocabulary(blob, offsets), indptr.astype(np.int64),
                    rows, counts, tf, generation=generation, revision=manifest.revision)
    if len(starts):  # mapped; each row's positions are checked when read
        main._by_row = (starts, positions)
    return main, (norm if len(norm) else None)


_DELTA_TYPES = ("<i8", "<i8", "<i8", "<i4", "<f4", "<i8", "<f8", "<i8", "<i8", "<i8")
# dead, ids, indptr, rows, counts, delta_main, norm, dead df (columns, values), offsets


def _save_delta(path: Path, index: LexicalIndex) -> None:
    d, v = index.delta, index._view
    blob, offsets = _vocab_blob(d.vocab)
    df_dead = v.df_dead if v.df_dead is not None else np.zeros(0, np.int64)
    dead_cols = np.flatnonzero(df_dead)
    head = {"version": MANIFEST_VERSION, "fields_version": FIELDS_VERSION,
            "base": index.main.generation, "revision": index.revision, "count": len(index),
            "postings": index.postings}
    _write(path, _DELTA_MAGIC, head, blob,
           [(index.dead, "<i8"), (d.ids, "<i8"), (d.indptr, "<i8"), (d.rows, "<i4"),
            (d.counts, "<f4"), (index.delta_main, "<i8"), (v.norm, "<f8"),
            (dead_cols, "<i8"), (df_dead[dead_cols], "<i8"), (offsets, "<i8")])


def _load_delta(path: Path, main: _Segment) -> LexicalIndex | None:
    """The index a delta file makes of ``main``; None when it belongs to another main file;
    ValueError when it is damaged."""
    from taskkb.lexical.index import LexicalIndex  # index.py imports this module

    head, blob, arrays = _read(path, _DELTA_MAGIC, _DELTA_TYPES)
    try:
        if head["base"] != main.generation:
            return None
        revision, count = int(head["revision"]), int(head["count"])
        postings = int(head["postings"])
        versions = (head["version"], head["fields_version"])
    except (TypeError, KeyError, ValueError):
        raise ValueError(f"lexical delta {path}: no manifest") from None
    dead, ids, indptr, rows, counts, at, norm, dead_cols, dead_df, offsets = (
        np.array(a) for a in arrays)  # small: copied, the file is not kept mapped
    tm = len(main.vocab)
    if (versions != (MANIFEST_VERSION, FIELDS_VERSION)
            or not _segment_ok(ids, indptr, rows, counts, offsets, len(blob), small=True)
            or len(at) != len(offsets) - 1 or len(dead_cols) != len(dead_df)
            or (len(at) and (int(at.max()) >= tm or int(at.min()) < -tm - 1))
            or (len(dead_cols) and (int(dead_cols.min()) < 0 or int(dead_cols.max()) >= tm))
            or (len(dead) > 1 and bool(np.any(np.diff(dead) <= 0)))
            or not _held(main.ids, dead).all()
            or bool((_held(main.ids, ids) & ~_held(dead, ids)).any())
            or len(norm) != len(main.ids) - len(dead) + len(ids) or len(norm) != count):
        raise ValueError(f"lexical delta {path}: inconsistent")
    vocab = list(Vocabulary(bytes(blob), offsets))
    delta = _Segment(ids, vocab, indptr, rows, counts)
    df_dead = np.zeros(tm, dtype=np.int64)
    df_dead[dead_cols] = dead_df
    index = LexicalIndex(main, delta, dead, revision, delta_main=at)
    index._view_cache = index._derive(norm=norm, df_dead=df_dead)
    if index.postings != postings:
        raise ValueError(f"lexical delta {path}: inconsistent")
    return index


def saved_revision(path: Path) -> int | None:
    """The store revision the saved files at ``path`` reflect (its delta's, when there is
    one for this main file), from their heads alone; None when there is no readable main
    file. A damaged delta can claim a revision that :meth:`LexicalIndex.load` then does
    not give: compare the loaded index's own."""
    head = _main_head(path)
    try:
        if head is None:
            return None
        revision, generation = int(head["manifest"]["revision"]), head.get("generation")
        extra = _main_head(delta_path(path), _DELTA_MAGIC)
        if extra is not None and extra.get("base") == generation:
            return int(extra["revision"])
        return revision
    except (KeyError, TypeError, ValueError):
        return None


def _main_head(path: Path, magic: bytes = _MAGIC) -> dict[str, Any] | None:
    """The head of the file at ``path``, read alone (None: no such file, or not one)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(len(magic)) != magic:
                return None
            (n,) = np.frombuffer(fh.read(8), dtype="<i8")
            head = json.loads(fh.read(int(n)))
        return head if isinstance(head, dict) else None
    except (OSError, ValueError):
        return None


def _generation_of(path: Path) -> str | None:
    """The generation named by the main file at ``path`` (None: none readable)."""
    head = _main_head(path)
    return None if head is None else str(head.get("generation"))


def _revision_of(path: Path) -> int | None:
    """The revision the main file at ``path`` was written at (None: none readable)."""
    try:
        head = _main_head(path)
        return None if head is None else int(head["manifest"]["revision"])
    except (KeyError, TypeError, ValueError):
        return None
