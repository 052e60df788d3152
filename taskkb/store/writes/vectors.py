"""Vectors and sub-tree references of stored tasks, and the models the vectors are of."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

import sqlalchemy as sa

from taskkb.store.records import EmbeddingRow, ModelLike, StoredModel
from taskkb.store.schema import embeddings, models, subtree_refs
from taskkb.store.sql import _chunks, _in, _insert_rows, _utcnow
from taskkb.store.writes.base import WriteState

if TYPE_CHECKING:
    import numpy as np


class VectorWrites(WriteState):
    """Writing the rows that hang off a task: its vectors (``embeddings``), its models and
    its sub-tree references (``subtree_refs``)."""

    def get_or_create_model(self, identity: ModelLike) -> StoredModel:
        """The model's row, recorded now if it is new."""
        found = self.find_model(identity)
        if found is not None:
            return found
        row = {
            "name": identity.name,
            "dim": int(identity.dim),
            "checksum": identity.checksum,
            "created_at": _utcnow(),
        }
        new_id = self._conn.execute(models.insert().returning(models.c.id), row).scalar_one()
        self.dirty = True
        return StoredModel(int(new_id), row["name"], row["dim"], row["checksum"])

    def put_vectors(
        self, method: str, model_id: int, task_ids: Sequence[int], vectors: np.ndarray
    ) -> int:
        """Store one (method, model)'s vectors for some tasks, replacing theirs; returns n.

        ``vectors`` is ``(n, d)``; stored as float32 little-endian bytes with their norm.
        """
        import numpy as np

        x = np.asarray(vectors)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[0] != len(task_ids):
            raise ValueError(f"{len(task_ids)} task ids for vectors of shape {x.shape}")
        if not len(task_ids):
            return 0
        x = np.ascontiguousarray(x, dtype="<f4")
        if not np.isfinite(x).all():
            raise ValueError("vectors must be finite")
        dim = int(x.shape[1])
        model_dim = self._model_dim(model_id)
        if model_dim is not None and model_dim != dim:
            raise ValueError(f"vectors of dim {dim} for model {model_id} of dim {model_dim}")
        ids = [int(i) for i in task_ids]
        last = {tid: row for row, tid in enumerate(ids)}  # one row per task: the last wins
        order = list(last)
        norms = np.linalg.norm(x.astype(np.float64), axis=1)
        e = embeddings.c
        stale = [tid for tid in order
                 if tid not in self._bare or (method, model_id, tid) in self._bare_put]
        self._bare_put.update((method, model_id, tid) for tid in order if tid in self._bare)
        for chunk in _chunks(stale, self._chunk):
            self._conn.execute(
                sa.delete(embeddings).where(
                    e.method == method, e.model_id == model_id, _in(self._conn, e.task_id, chunk)
                )
            )
        rows = [
            {
                "task_id": tid,
                "method": method,
                "model_id": model_id,
                "dim": dim,
                "vector": x[last[tid]].tobytes(),
                "norm": float(norms[last[tid]]),
                "seq": self.seq,
            }
            for tid in order
        ]
        _insert_rows(self._conn, embeddings, rows)
        self.dirty = True
        return len(rows)

    def put_embeddings(self, rows: Iterable[EmbeddingRow]) -> int:
        """Store vectors row by row (grouped into one bulk write per method and model)."""
        import numpy as np

        groups: dict[tuple[str, int], list[EmbeddingRow]] = {}
        for row in rows:
            groups.setdefault((row.method, row.model_id), []).append(row)
        n = 0
        for (method, model_id), group in groups.items():
            dims = {np.asarray(r.vector).shape for r in group}
            if len(dims) != 1:
                raise ValueError(f"vectors of several shapes for {method}/{model_id}: {dims}")
            matrix = np.stack([np.asarray(r.vector, dtype=np.float32) for r in group])
            n += self.put_vectors(method, model_id, [r.task_id for r in group], matrix)
        return n

    def _model_dim(self, model_id: int) -> int | None:
        if model_id not in self._model_dims:
            dim = self._conn.execute(
                sa.select(models.c.dim).where(models.c.id == model_id)
            ).scalar_one_or_none()
            if dim is None:
                return None  # unknown: the foreign key refuses the rows
            self._model_dims[model_id] = int(dim)
        return self._model_dims[model_id]

    def set_refs(self, task_id: int, refs: Mapping[str, bool] | Iterable[str]) -> None:
        """Replace the sub-tree IDs a task refers to (``{ref_id: resolved}``; a plain
        iterable of IDs means all unresolved)."""
        self.set_refs_many({task_id: refs})

    def set_refs_many(self, refs: Mapping[int, Mapping[str, bool] | Iterable[str]]) -> None:
        """:meth:`set_refs` for many tasks in one bulk write."""
        if not refs:
            return
        ids = [int(i) for i in refs]
        stale = [i for i in ids if i not in self._bare or i in self._bare_refs_put]
        self._bare_refs_put.update(i for i in ids if i in self._bare)
        for chunk in _chunks(stale, self._chunk):
            self._conn.execute(
                sa.delete(subtree_refs).where(_in(self._conn, subtree_refs.c.task_id, chunk)))
        rows = []
        for task_id, given in refs.items():
            pairs = given.items() if isinstance(given, Mapping) else ((r, False) for r in given)
            for ref_id, resolved in dict(pairs).items():
                rows.append({"task_id": int(task_id), "ref_id": ref_id, "resolved": bool(resolved)})
        _insert_rows(self._conn, subtree_refs, rows)
        self.dirty = True
