"""FAISS nearest-neighbour search by angular similarity, derived from the store.

One index per (method, model). Vectors are L2-normalised so that inner product is cosine
(``IndexFlatIP`` exact, or ``IndexHNSWFlat`` with ``METRIC_INNER_PRODUCT`` approximate), and
wrapped in ``IndexIDMap2`` so that FAISS ids are the database's task ids. Scores are reported
as the paper's angular similarity, Eq. (4).

The index is derived data. Its file is written atomically (temporary file, fsync, rename)
and carries a JSON manifest (kind, model, count, highest id, store revision) in its header;
whoever opens it compares the manifest with the store and catches up or rebuilds. Task
norms are kept beside the vectors so magnitude similarity (Eq. 5) can re-rank without touching
the database.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from taskkb.similarity import angular_from_cosine

IndexKind = Literal["flat", "hnsw"]
BATCH_FOR_THREADS = 64  # queries at once from which FAISS may use every core
DEFAULT_THREADS = os.cpu_count() or 1
MANIFEST_VERSION = 2  # 2: a flat index's file holds its unit vectors, not a FAISS blob
RESCORE_MARGIN = 16  # candidates asked for beyond k
TIE_BAND = 1e-5  # every row within this of the k-th float32 score is re-scored exactly


@dataclass(frozen=True)
class Manifest:
    """What an index file holds, checked against the store on open."""

    kind: str
    method: str
    model: str  # "name:dim:checksum"
    dim: int
    count: int
    max_id: int
    revision: int
    version: int = MANIFEST_VERSION


class Hits(NamedTuple):
    """Search results for one query, best first."""

    ids: np.ndarray  # int64
    cosine: np.ndarray  # float64

    @property
    def angular(self) -> np.ndarray:
        """Eq. (4) of each hit."""
        return angular_from_cosine(self.cosine)


def normalized(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise unit vectors (zero rows stay zero) as contiguous float32, and the norms."""
    x = np.ascontiguousarray(vectors, dtype=np.float32)
    if x.ndim == 1:
        x = x[None, :]
    norms = np.linalg.norm(x.astype(np.float64), axis=1)
    safe = np.where(norms > 0, norms, 1.0).astype(np.float32)
    return np.ascontiguousarray(x / safe[:, None]), norms


def exact_hits(ids: np.ndarray, unit_rows: np.ndarray, query: np.ndarray, k: int) -> Hits:
    """The best ``k`` of some candidates, re-scored exactly: the float64 cosine of their
    stored (float32) unit vectors with the (float32) unit query, best first, ties by lower
    id. FAISS's float32 scores only choose the candidates; every path that searches (the
    index, the memory-mapped file of :class:`FlatVectors`) orders them by these, so they
    agree to the last bit."""
    ids = np.asarray(ids, dtype=np.int64)
    rows = np.asarray(unit_rows, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    # Normalised again in float64: a float32 unit vector's length is 1 only to ~1e-7, and
    # Eq. (4) near cos = 1 magnifies that to ~1e-4 (a task would not be 1.0 like itself).
    # Row by row (not a matrix product, whose summation order depends on the number of
    # rows): a task's cosine must not depend on which other candidates were re-scored.
    norms = np.sqrt((rows * rows).sum(axis=1)) * float(np.sqrt((q * q).sum()))
    cos = (rows * q).sum(axis=1) / np.where(norms > 0, norms, 1.0)
    order = np.lexsort((ids, -cos))[:k]
    return Hits(ids[order], np.clip(cos[order], -1.0, 1.0))


def _candidates(ids: np.ndarray, cos: np.ndarray, banned: set[int], k: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """FAISS's answers that are not banned and lie within :data:`TIE_BAND` of the k-th best
    of them (all of them when there are k or fewer), best first."""
    pairs = [(i, c) for i, c in zip(ids.tolist(), cos.tolist(), strict=True)
             if i != -1 and i not in banned]
    if len(pairs) > k:
        cut = pairs[k - 1][1] - TIE_BAND
        pairs = [p for p in pairs if p[1] >= cut]
    return (np.array([i for i, _ in pairs], dtype=np.int64),
            np.array([c for _, c in pairs], dtype=np.float64))


def lowest_ids(ids: np.ndarray, k: int, banned: Iterable[int],
               allow: np.ndarray | None) -> Hits:
    """The answer to a zero query vector (no direction: as near to every task): the ``k``
    lowest ids that may be answers, each with cosine 0."""
    ok = ~np.isin(ids, np.fromiter((int(i) for i in banned), dtype=np.int64))
    if allow is not None:
        ok &= np.isin(ids, allow)
    chosen = np.sort(ids[ok])[:k].astype(np.int64)
    return Hits(chosen, np.zeros(len(chosen)))


class _IdTable:
    """Sorted task ids with their original norms (shared by both kinds of index object)."""

    _ids: np.ndarray
    _norms: np.ndarray

    def __contains__(self, task_id: object) -> bool:
        if not isinstance(task_id, int | np.integer):
            return False
        at = int(np.searchsorted(self._ids, task_id))
        return at < len(self._ids) and int(self._ids[at]) == task_id

    def norm_of(self, ids: np.ndarray) -> np.ndarray:
        """The original (pre-normalisation) norms of ids."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(self._ids) == 0 or len(ids) == 0:
            return np.zeros(len(ids), dtype=np.float64)
        at = np.minimum(np.searchsorted(self._ids, ids), len(self._ids) - 1)
        return np.where(self._ids[at] == ids, self._norms[at], 0.0)

    def contains(self, ids: np.ndarray) -> np.ndarray:
        """For each id, whether the index holds it (vectorised ``in``)."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(self._ids) == 0:
            return np.zeros(len(ids), dtype=bool)
        at = np.minimum(np.searchsorted(self._ids, ids), len(self._ids) - 1)
        return self._ids[at] == ids


def load_faiss() -> None:
    """Import FAISS now (0.1–0.15 s), at a moment when the CPU would otherwise wait, rather
    than when the first index is made (this module imports it only where it is used)."""
    import faiss  # noqa: F401


class VectorIndex(_IdTable):
    """A FAISS index over unit vectors with database ids, plus each id's original norm."""

    def __init__(
        self, dim: int, kind: IndexKind = "flat", hnsw_m: int = 32, ef_search: int = 128
    ) -> None:
        import faiss

        self.dim = dim
        self.kind: IndexKind = kind
        if kind == "flat":
            base = faiss.IndexFlatIP(dim)
        elif kind == "hnsw":
            base = faiss.IndexHNSWFlat(dim, hnsw_m, faiss.METRIC_INNER_PRODUCT)
            base.hnsw.efConstruction = max(40, 2 * hnsw_m)
            base.hnsw.efSearch = ef_search
        else:
            raise ValueError(f"unknown index kind {kind!r}: 'flat' or 'hnsw'")
        self._faiss = faiss.IndexIDMap2(base)
        # Task ids (ascending) and their original norms: arrays, not a dict, so that a saved
        # index of a million vectors loads without building a million Python objects.
        self._ids = np.zeros(0, dtype=np.int64)
        self._norms = np.zeros(0, dtype=np.float64)
        self.max_id = 0

    def __len__(self) -> int:
        return int(self._faiss.ntotal)

    def add(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        """Add vectors under database ids (ids new to the index)."""
        if len(ids) == 0:
            return
        ids, norms = self._feed(ids, vectors)
        all_ids = np.concatenate([self._ids, ids])
        order = np.argsort(all_ids, kind="stable")
        self._ids = all_ids[order]
        self._norms = np.concatenate([self._norms, norms])[order]
        self.max_id = max(self.max_id, int(ids.max()))

    @classmethod
    def from_chunks(cls, dim: int, kind: IndexKind,
                    chunks: Iterable[tuple[np.ndarray, np.ndarray]]) -> VectorIndex:
        """An index of ``(ids, vectors)`` chunks of new ids (a store's, read in pages): as
        :meth:`add` of each, with the id table made once at the end rather than grown and
        sorted again for each chunk (0.55 of the time at a million vectors)."""
        index = cls(dim, kind)
        id_parts: list[np.ndarray] = []
        norm_parts: list[np.ndarray] = []
        for ids, vectors in chunks:
            if len(ids) == 0:
                continue
            ids, norms = index._feed(ids, vectors)
            id_parts.append(ids)
            norm_parts.append(norms)
        if id_parts:
            all_ids = np.concatenate(id_parts)
            all_norms = np.concatenate(norm_parts)
            if len(all_ids) > 1 and not bool(np.all(all_ids[1:] > all_ids[:-1])):
                order = np.argsort(all_ids, kind="stable")
                all_ids, all_norms = all_ids[order], all_norms[order]
            index._ids, index._norms = all_ids, all_norms
            index.max_id = int(all_ids[-1])
        return index

    def _feed(self, ids: np.ndarray, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Give FAISS the unit vectors under their ids; the ids (int64) and the original
        norms, for the id table (:meth:`add` and :meth:`from_chunks` keep it)."""
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        unit, norms = normalized(vectors)
        if unit.shape[1] != self.dim:
            raise ValueError(f"vectors of dim {unit.shape[1]} into an index of dim {self.dim}")
        self._faiss.add_with_ids(unit, ids)
        return ids, norms

    def remove(self, ids: Iterable[int]) -> bool:
        """Remove ids; False when this kind of index cannot (HNSW: rebuild instead)."""
        wanted = np.fromiter(ids, dtype=np.int64)
        if self.kind != "flat":
            return False
        if len(wanted):
            self._faiss.remove_ids(wanted)
            keep = ~np.isin(self._ids, wanted)
            self._ids, self._norms = self._ids[keep], self._norms[keep]
        return True

    def unit_vectors(self, ids: np.ndarray) -> np.ndarray:
        """The stored (unit) vectors of ids that are in the index, ``(n, dim)`` float64."""
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        if len(ids) == 0:
            return np.zeros((0, self.dim), dtype=np.float64)
        return np.asarray(self._faiss.reconstruct_batch(ids), dtype=np.float64)

    def search(
        self,
        queries: np.ndarray,
        k: int,
        exclude: Iterable[int] = (),
        allow: np.ndarray | None = None,
    ) -> list[Hits]:
        """The ``k`` nearest stored vectors of each query, by cosine.

        Args:
            queries: ``(n, dim)`` or ``(dim,)`` query vectors (normalised here).
            k: how many hits per query.
            exclude: ids never returned (the query task itself).
            allow: when given, only these ids are searched (a category's tasks).
        """
        import faiss

        unit, _ = normalized(queries)
        banned = set(exclude)
        total = len(self) if allow is None else len(allow)
        if total == 0 or k <= 0:
            empty = Hits(np.zeros(0, np.int64), np.zeros(0))
            return [empty for _ in range(unit.shape[0])]
        want = min(len(self), k + len(banned) + RESCORE_MARGIN)
        params = None
        if allow is not None:
            selector = faiss.IDSelectorBatch(np.ascontiguousarray(allow, dtype=np.int64))
            params = (
                faiss.SearchParametersHNSW(sel=selector, efSearch=self._ef_search())
                if self.kind == "hnsw"
                else faiss.SearchParameters(sel=selector)
            )
        # A few queries run faster on one thread: OpenMP's start-up and the second core
        # (often a hyper-thread) cost more than they bring (bench/bench_query.py).
        faiss.omp_set_num_threads(1 if unit.shape[0] < BATCH_FOR_THREADS else DEFAULT_THREADS)
        cos, ids = self._faiss.search(unit, want, params=params)  # candidates only
        out = []
        for query, row_cos, row_ids in zip(unit, cos, ids, strict=True):
            if not query.any():  # a zero vector is as near to every task: the lowest ids
                out.append(lowest_ids(self._ids, k, banned, allow))
                continue
            size = want
            while True:
                keep, kept_cos = _candidates(row_ids, row_cos, banned, k)
                # Rows tied with the k-th best may lie beyond what FAISS returned: ask for
                # more until the last one returned is below the band.
                if size >= len(self) or not len(kept_cos) or (
                        row_cos[-1] < kept_cos[min(k, len(kept_cos)) - 1] - TIE_BAND):
                    break
                size = min(len(self), 2 * size)
                more_cos, more_ids = self._faiss.search(query[None, :], size, params=params)
                row_cos, row_ids = more_cos[0], more_ids[0]
            rows = self._faiss.reconstruct_batch(keep) if len(keep) else np.zeros((0, self.dim))
            out.append(exact_hits(keep, rows, query, k))
        return out

    def _ef_search(self) -> int:
        import faiss

        return int(faiss.downcast_index(self._faiss.index).hnsw.efSearch)

    def set_ef_search(self, ef: int) -> None:
        """HNSW's search breadth (recall against speed); no effect on a flat index."""
        if self.kind == "hnsw":
            import faiss

            faiss.downcast_index(self._faiss.index).hnsw.efSearch = ef

    # -- files ---------------------------------------------------------------------------

    def save(self, path: Path, manifest: Manifest) -> None:
        """Write manifest, norms and FAISS index as one file, atomically (fsync + rename).

        One file rather than three: whoever reads it gets a manifest that describes exactly
        the vectors beside it, whatever other processes were writing at the time.
        """
        import faiss

        path.parent.mkdir(parents=True, exist_ok=True)
        ids = self._ids.astype("<i8")
        norms = self._norms.astype("<f8")
        if self.kind == "flat":  # the unit vectors in id order: memory-mappable, no FAISS
            body = (np.asarray(self._faiss.reconstruct_batch(self._ids), dtype="<f4")
                    if len(ids) else np.zeros((0, self.dim), dtype="<f4")).tobytes()
        else:
            body = faiss.serialize_index(self._faiss).tobytes()
        head = json.dumps(asdict(manifest)).encode()
        head += b" " * (-(len(_MAGIC) + 16 + len(head)) % 64)  # arrays start aligned
        parts = [
            _MAGIC,
            np.array([len(head), len(ids)], dtype="<i8").tobytes(),
            head,
            ids.tobytes(),
            norms.tobytes(),
            body,
        ]
        _atomic_write(path, parts)

    @classmethod
    def load(cls, path: Path) -> tuple[VectorIndex, Manifest]:
        """Read an index written by :meth:`save`; raises ValueError when anything is off."""
        import faiss

        try:
            raw = path.read_bytes()
            if not raw.startswith(_MAGIC):
                raise ValueError("not a taskkb index file")
            at = len(_MAGIC)
            head_len, n = (int(x) for x in np.frombuffer(raw[at : at + 16], dtype="<i8"))
            at += 16
            manifest = Manifest(**json.loads(raw[at : at + head_len]))
            at += head_len
            ids = np.frombuffer(raw[at : at + 8 * n], dtype="<i8").astype(np.int64)
            at += 8 * n
            norms = np.frombuffer(raw[at : at + 8 * n], dtype="<f8").astype(np.float64)
            at += 8 * n
            if len(ids) != n or len(norms) != n:
                raise ValueError("truncated")
            if manifest.kind == "flat":
                if len(raw) != at + 4 * n * manifest.dim:
                    raise ValueError("truncated")
                unit = np.frombuffer(raw, dtype="<f4", offset=at).reshape(n, manifest.dim)
                index = faiss.IndexIDMap2(faiss.IndexFlatIP(manifest.dim))
                if n:
                    index.add_with_ids(np.ascontiguousarray(unit, dtype=np.float32), ids)
            else:
                index = faiss.deserialize_index(np.frombuffer(raw, dtype=np.uint8, offset=at))
        except (OSError, ValueError, TypeError, KeyError, RuntimeError) as exc:
            raise ValueError(f"unreadable index {path}: {exc}") from None
        if manifest.version != MANIFEST_VERSION:
            raise ValueError(f"index {path}: manifest version {manifest.version}")
        if index.ntotal != manifest.count or n != manifest.count:
            raise ValueError(f"index {path}: holds {index.ntotal}, manifest says {manifest.count}")
        if index.d != manifest.dim:
            raise ValueError(f"index {path}: dim {index.d}, manifest says {manifest.dim}")
        self = cls.__new__(cls)
        self.dim = manifest.dim
        self.kind = "hnsw" if manifest.kind == "hnsw" else "flat"
        self._faiss = index
        order = np.argsort(ids, kind="stable")
        self._ids, self._norms = ids[order], norms[order]
        self.max_id = int(ids.max()) if n else 0
        return self, manifest


_MAGIC = b"TASKKB-INDEX-2\n"


STALE_TEMPORARY_SECONDS = 3600.0


def _remove_stale_temporaries(path: Path) -> None:
    """Delete what a writer of ``path`` killed mid-write left (its temporary file), once it
    is an hour old: a younger one may be another process's write in progress."""
    import glob
    import time

    cutoff = time.time() - STALE_TEMPORARY_SECONDS
    for tmp in path.parent.glob(f"{glob.escape(path.name)}.*.tmp"):
        try:
            if tmp.stat().st_mtime < cutoff:
                tmp.unlink()
        except OSError:
            pass  # gone already, or not ours to remove


def _atomic_write(path: Path, data: bytes | Iterable[bytes | memoryview]) -> None:
    """Write ``data`` (or its parts, one after another: no joined copy) to ``path``
    atomically: a temporary file beside it, fsync, rename."""
    import tempfile

    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            for part in ([data] if isinstance(data, bytes | bytearray) else data):
                fh.write(part)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class FlatVectors(_IdTable):
    """A saved flat index read without FAISS: its file memory-mapped, searched with numpy.

    For a one-shot query (``taskkb similar --id``) this skips importing FAISS and copying
    the index into it; the answers are those of :class:`VectorIndex` (both order their
    candidates by :func:`exact_hits`; a test compares them).
    """

    kind: IndexKind = "flat"

    def __init__(self, ids: np.ndarray, norms: np.ndarray, unit: np.ndarray) -> None:
        self._ids, self._norms, self._unit = ids, norms, unit
        self.dim = int(unit.shape[1])
        self.max_id = int(ids[-1]) if len(ids) else 0

    @classmethod
    def open(cls, path: Path, *, populate: bool = True) -> tuple[FlatVectors, Manifest]:
        """Map a flat index file written by :meth:`VectorIndex.save`; ValueError when it is
        not one, or anything is off. ``populate``: its pages mapped in one call, for a
        query that scans them all (one fault per page costs more than the scan); not for
        one that reads a few rows (a hybrid query, whose dense search is mostly skipped)."""
        import mmap

        flags = mmap.MAP_SHARED | (getattr(mmap, "MAP_POPULATE", 0) if populate else 0)
        try:
            with open(path, "rb") as fh:
                mapped = mmap.mmap(fh.fileno(), 0, flags=flags, prot=mmap.PROT_READ)
            if mapped[: len(_MAGIC)] != _MAGIC:
                raise ValueError("not a taskkb index file")
            at = len(_MAGIC)
            head_len, n = (int(x) for x in np.frombuffer(mapped, "<i8", 2, at))
            at += 16
            manifest = Manifest(**json.loads(mapped[at : at + head_len]))
            at += head_len
            if manifest.version != MANIFEST_VERSION or manifest.kind != "flat":
                raise ValueError("not a flat index of this version")
            if n != manifest.count or len(mapped) != at + n * (16 + 4 * manifest.dim):
                raise ValueError("truncated")
            ids = np.frombuffer(mapped, "<i8", n, at)
            norms = np.frombuffer(mapped, "<f8", n, at + 8 * n)
            unit = np.frombuffer(mapped, "<f4", n * manifest.dim, at + 16 * n).reshape(
                n, manifest.dim)
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"unreadable index {path}: {exc}") from None
        return cls(ids, norms, unit), manifest

    def __len__(self) -> int:
        return len(self._ids)

    def unit_vectors(self, ids: np.ndarray) -> np.ndarray:
        """The stored (unit) vectors of ids that are in the index, ``(n, dim)`` float64."""
        ids = np.asarray(ids, dtype=np.int64)
        at = np.searchsorted(self._ids, ids[self.contains(ids)])
        return np.asarray(self._unit[at], dtype=np.float64)

    def search(self, queries: np.ndarray, k: int, exclude: Iterable[int] = (),
               allow: np.ndarray | None = None) -> list[Hits]:
        """:meth:`VectorIndex.search`, by a scan of the mapped vectors."""
        unit, _ = normalized(queries)
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        mask = np.ones(len(self._ids), dtype=bool)
        if len(banned):
            mask &= ~np.isin(self._ids, banned)
        if allow is not None:
            mask &= np.isin(self._ids, allow)
        rows = np.flatnonzero(mask)
        out = []
        for query in unit:
            if k <= 0 or not len(rows):
                out.append(Hits(np.zeros(0, np.int64), np.zeros(0)))
                continue
            if not query.any():
                out.append(lowest_ids(self._ids, k, banned, allow))
                continue
            if len(rows) * 4 < len(mask):  # a small allow list: only its rows
                scores = self._unit[rows] @ query
            else:  # a few left out: score every row (no copy of the mapped matrix)
                scores = self._unit @ query
                if len(rows) < len(mask):
                    scores = scores[rows]
            cand = rows
            if len(rows) > k:  # every row within the band of the k-th best, ties included
                kth = -np.partition(-scores, k - 1)[k - 1]
                cand = rows[scores >= kth - TIE_BAND]
            out.append(exact_hits(self._ids[cand], self._unit[cand], query, k))
        return out
