"""Reading: :class:`Reader`, the queries over one connection."""

from __future__ import annotations

from collections.abc import Collection, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy import bindparam
from sqlalchemy.engine import Connection

from taskkb.errors import TaskKBError
from taskkb.store.lookups import Lookups, TermsRow
from taskkb.store.packing import unpack
from taskkb.store.records import (
    STDIN_SOURCE,
    EmbeddingStats,
    ModelLike,
    StoredModel,
    StoredTask,
    TaskSummary,
)
from taskkb.store.schema import (
    embeddings,
    models,
    removals,
    sources,
    subtree_refs,
    task_sources,
    tasks,
)
from taskkb.store.sql import _aware, _chunks, _in, lookup_chunk
from taskkb.store.summary import max_task_id

if TYPE_CHECKING:
    import numpy as np


_TASK_COLUMNS = (
    tasks.c.id,
    tasks.c.tree_id,
    tasks.c.source,
    tasks.c.category,
    tasks.c.tags,
    tasks.c.meta,
    tasks.c.tree_json,
    sources.c.data.label("source_data"),
    tasks.c.content_hash,
    tasks.c.created_at,
    tasks.c.updated_at,
)


_TASKS_WITH_SOURCES = tasks.outerjoin(sources, tasks.c.source_id == sources.c.id)


def _select_tasks() -> sa.Select[Any]:
    """Whole task rows, with their source text."""
    return sa.select(*_TASK_COLUMNS).select_from(_TASKS_WITH_SOURCES)


_SUMMARY_COLUMNS = (tasks.c.id, tasks.c.tree_id, tasks.c.category, tasks.c.source,
                    tasks.c.tags)


def _summary(row: Any) -> TaskSummary:
    return TaskSummary(row[0], row[1], row[2], row[3], tuple(row[4] or ()))


def _task(row: Any) -> StoredTask:
    return StoredTask(
        id=row.id,
        tree_id=row.tree_id,
        source=row.source,
        category=row.category,
        tags=tuple(row.tags or ()),
        meta=dict(row.meta or {}),
        canonical_json=unpack(row.tree_json),
        source_xml=None if row.source_data is None else unpack(row.source_data),
        content_hash=row.content_hash,
        created_at=_aware(row.created_at),
        updated_at=_aware(row.updated_at),
    )


def _vectors(blobs: Sequence[bytes], context: str) -> np.ndarray:
    """``(n, d)`` float32 from little-endian float32 blobs of one length."""
    import numpy as np

    if not blobs:
        return np.zeros((0, 0), dtype=np.float32)
    width = len(blobs[0])
    if width % 4 or any(len(b) != width for b in blobs):
        raise TaskKBError(f"corrupt vectors in the store ({context}): lengths differ")
    buf = bytearray(b"".join(blobs))  # one copy, writable
    return np.frombuffer(buf, dtype="<f4").reshape(len(blobs), width // 4).astype(
        np.float32, copy=False
    )


class Reader:
    """Queries over one connection (a :meth:`Store.snapshot` or a :class:`Transaction`)."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._chunk = lookup_chunk(conn)
        self.lookups = Lookups.over(conn)
        """The small reads of a query, as the light path runs them (one SQL text each)."""
        self._max_id = max_task_id(conn.dialect.name)
        self.stable = False
        """True for a read-only snapshot (:meth:`Store.pinned`): its revision is read once."""
        self._revision: int | None = None

    def revision(self) -> int:
        """The store's generation: it grows with every committed change, by any process."""
        if not self.stable:
            return self.lookups.revision()
        if self._revision is None:
            self._revision = self.lookups.revision()
        return self._revision

    def is_empty(self) -> bool:
        """Whether there is no stored task (cheaper than ``count() == 0``)."""
        return self.lookups.is_empty()

    def count(self) -> int:
        """Number of stored tasks."""
        return int(self._conn.execute(sa.select(sa.func.count()).select_from(tasks)).scalar_one())

    def get_task(self, task_id: int) -> StoredTask | None:
        """One task by id, or None (also for an id no task can have here)."""
        if not 1 <= task_id <= self._max_id:
            return None
        row = self._conn.execute(_select_tasks().where(tasks.c.id == task_id)).first()
        return _task(row) if row is not None else None

    def get_tasks(self, task_ids: Sequence[int]) -> list[StoredTask]:
        """Tasks by id, in the order asked; unknown ids are left out."""
        found: dict[int, StoredTask] = {}
        unique = self._storable(task_ids)
        for chunk in _chunks(unique, self._chunk):
            q = _select_tasks().where(_in(self._conn, tasks.c.id, chunk))
            found.update((r.id, _task(r)) for r in self._conn.execute(q))
        return [found[i] for i in unique if i in found]

    def get_task_summaries(self, task_ids: Sequence[int]) -> list[TaskSummary]:
        """What a result prints (id, tree ID, category, source), in the order asked;
        unknown ids are left out. No tree or source text is fetched."""
        return self.lookups.summaries_in_order(self._storable(task_ids))

    def _storable(self, task_ids: Iterable[int]) -> list[int]:
        """The distinct ids, in order, that a task can have here (1 to the id type's
        largest): any other names no task, and is not sent to the database."""
        return [i for i in dict.fromkeys(int(i) for i in task_ids) if 1 <= i <= self._max_id]

    def terms_row(self, task_id: int) -> TermsRow | None:
        """What a task's lexical terms are read from (no dates, tags or hash), or None."""
        return self.lookups.terms_row(task_id)

    def find_summaries(self, *, category: str | None = None, limit: int | None = None
                       ) -> list[TaskSummary]:
        """The light form of :meth:`find_tasks` by category, by id (what ``taskkb list``
        prints)."""
        q = sa.select(*_SUMMARY_COLUMNS).order_by(tasks.c.id)
        if category is not None:
            q = q.where(tasks.c.category == category)
        if limit is not None:
            q = q.limit(limit)
        return [_summary(r) for r in self._conn.execute(q)]

    def find_tasks(
        self,
        *,
        tree_id: str | None = None,
        category: str | None = None,
        source: str | None = None,
        limit: int | None = None,
    ) -> list[StoredTask]:
        """Tasks matching every given field, by id (``source``: a file holding the tree,
        or ``"-"`` for trees read from standard input)."""
        q = _select_tasks().order_by(tasks.c.id)
        if tree_id is not None:
            q = q.where(tasks.c.tree_id == tree_id)
        if category is not None:
            q = q.where(tasks.c.category == category)
        if source == STDIN_SOURCE:
            q = q.where(tasks.c.from_stdin.is_(True))
        elif source is not None:
            held = sa.select(task_sources.c.task_id).where(task_sources.c.source == source)
            q = q.where(tasks.c.id.in_(held))
        if limit is not None:
            q = q.limit(limit)
        return [_task(r) for r in self._conn.execute(q)]

    def tasks_by_tree_id(self, tree_id: str) -> list[StoredTask]:
        """Every task whose tree has this ID (for resolving ``<SubTree ID>`` across files)."""
        return self.find_tasks(tree_id=tree_id)

    def ids_by_content_hash(self, hashes: Sequence[str]) -> dict[str, int]:
        """The ids of the stored tasks with these content hashes (absent ones left out)."""
        found: dict[str, int] = {}
        for chunk in _chunks(list(dict.fromkeys(hashes)), self._chunk):
            q = sa.select(tasks.c.content_hash, tasks.c.id).where(
                _in(self._conn, tasks.c.content_hash, chunk))
            found.update((r[0], r[1]) for r in self._conn.execute(q))
        return found

    def sources_of(self, task_id: int) -> list[str]:
        """The files holding a task's tree (``"-"`` first when it was read from stdin)."""
        o = task_sources.c
        q = sa.select(o.source).where(o.task_id == task_id).order_by(o.source)
        files = list(self._conn.execute(q).scalars())
        stdin = self._conn.execute(
            sa.select(tasks.c.from_stdin).where(tasks.c.id == task_id)
        ).scalar_one_or_none()
        return [STDIN_SOURCE, *files] if stdin else files

    def own_definitions(self, task_ids: Collection[int], tree_ids: Collection[str]
                        ) -> dict[int, set[str]]:
        """Of these tree IDs, those that a file holding each task defines itself (a task
        whose file has its own ``<BehaviorTree ID="X">`` uses that X, as BehaviorTree.CPP
        does, whatever other files define)."""
        o = task_sources.c
        files: dict[int, set[str]] = {int(i): set() for i in task_ids}
        for chunk in _chunks(sorted(files), self._chunk):
            q = sa.select(o.task_id, o.source).where(_in(self._conn, o.task_id, chunk))
            for task_id, source in self._conn.execute(q):
                files[int(task_id)].add(source)
        wanted = set(tree_ids)
        defines: dict[str, set[str]] = {}
        all_files = sorted(set().union(*files.values())) if files else []
        for chunk in _chunks(all_files, self._chunk):
            q = sa.select(o.source, o.tree_id).where(_in(self._conn, o.source, chunk))
            for source, tree_id in self._conn.execute(q):
                if tree_id in wanted:
                    defines.setdefault(source, set()).add(tree_id)
        return {i: set().union(*(defines.get(f, set()) for f in fs)) if fs else set()
                for i, fs in files.items()}

    def task_ids(self, *, category: str | None = None) -> list[int]:
        """Every task id (of a category), ascending."""
        q = sa.select(tasks.c.id).order_by(tasks.c.id)
        if category is not None:
            q = q.where(tasks.c.category == category)
        return list(self._conn.execute(q).scalars())

    def models(self) -> list[StoredModel]:
        """Every model that was recorded, by id."""
        q = sa.select(models.c.id, models.c.name, models.c.dim, models.c.checksum)
        return [StoredModel(*r) for r in self._conn.execute(q.order_by(models.c.id))]

    def find_model(self, identity: ModelLike) -> StoredModel | None:
        """The recorded model with this identity, or None."""
        q = sa.select(models.c.id, models.c.name, models.c.dim, models.c.checksum).where(
            models.c.name == identity.name,
            models.c.dim == int(identity.dim),
            models.c.checksum == identity.checksum,
        )
        row = self._conn.execute(q).first()
        return StoredModel(*row) if row is not None else None

    def embedding_stats(self, method: str, model_id: int) -> EmbeddingStats:
        """Count, highest task id and newest ``seq`` of one (method, model)'s vectors."""
        e = embeddings.c
        q = sa.select(sa.func.count(), sa.func.max(e.task_id), sa.func.max(e.seq)).where(
            e.method == method, e.model_id == model_id
        )
        n, max_id, max_seq = self._conn.execute(q).one()
        return EmbeddingStats(int(n), int(max_id or 0), int(max_seq or 0))

    def max_embedding_id(self, method: str, model_id: int) -> int:
        """Highest task id with a vector of this (method, model); 0 when none."""
        return self.embedding_stats(method, model_id).max_task_id

    def iter_embeddings(
        self,
        method: str,
        model_id: int,
        *,
        after_id: int = 0,
        since: int = 0,
        batch: int = 10_000,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``(task_ids int64 (n,), vectors float32 (n, d))`` chunks in task-id order.

        Only tasks with ids above ``after_id`` and vectors written after revision ``since``
        (``since=0``: all). Each chunk is one keyset-paged query, so memory stays bounded.
        """
        import numpy as np

        if batch <= 0:
            raise ValueError("batch must be positive")
        # Through the driver's cursor (Lookups): half the time of SQLAlchemy's rows for a
        # million vectors (docs/performance.md).
        last = int(after_id)
        while True:
            rows = self.lookups.vector_page(method, model_id, last, batch, since)
            if not rows:
                return
            ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            yield ids, _vectors([r[1] for r in rows], f"{method}/{model_id}")
            last = int(ids[-1])
            if len(rows) < batch:
                return

    def get_embeddings(
        self, method: str, model_id: int, task_ids: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The vectors of some tasks (those that have one), in ascending task-id order."""
        import numpy as np

        e = embeddings.c
        found: dict[int, bytes] = {}
        for chunk in _chunks(list(dict.fromkeys(int(i) for i in task_ids)), self._chunk):
            q = sa.select(e.task_id, e.vector).where(
                e.method == method, e.model_id == model_id, _in(self._conn, e.task_id, chunk)
            )
            found.update((r[0], r[1]) for r in self._conn.execute(q))
        ids = sorted(found)
        return np.array(ids, dtype=np.int64), _vectors([found[i] for i in ids], method)

    def text_rows(
        self, task_ids: Sequence[int] | None = None, *, after_id: int = 0, batch: int = 2_000
    ) -> Iterator[list[tuple[int, str, str, str | None, bool]]]:
        """``(id, tree_id, canonical_json, source_xml, is_main)`` pages in id order, for the
        lexical index: every task, or only ``task_ids``. Nothing else is fetched, and each
        source text of a page is read and unpacked once (the tasks of one file share it:
        the same ``str``)."""
        t = tasks.c
        cols = (t.id, t.tree_id, t.tree_json, t.source_id, t.meta)

        def rows(q: Any) -> list[tuple[int, str, str, str | None, bool]]:
            got = self._conn.execute(q).all()
            texts = self._source_texts({r[3] for r in got if r[3] is not None})
            return [(r[0], r[1], unpack(r[2]), texts.get(r[3]),
                     bool((r[4] or {}).get("main", False))) for r in got]

        if task_ids is not None:
            wanted = sorted({int(i) for i in task_ids})
            for chunk in _chunks(wanted, self._chunk):
                yield rows(sa.select(*cols).where(_in(self._conn, t.id, chunk)).order_by(t.id))
            return
        q = sa.select(*cols).where(t.id > bindparam("after")).order_by(t.id).limit(batch)
        last = int(after_id)
        while True:
            page = rows(q.params(after=last))
            if not page:
                return
            yield page
            last = page[-1][0]
            if len(page) < batch:
                return

    def _source_texts(self, source_ids: Collection[int]) -> dict[int, str]:
        """Source texts by id, each unpacked once."""
        found: dict[int, str] = {}
        s = sources.c
        for chunk in _chunks(sorted(source_ids), self._chunk):
            q = sa.select(s.id, s.data).where(_in(self._conn, s.id, chunk))
            found.update((int(i), unpack(d)) for i, d in self._conn.execute(q))
        return found

    def source_stats(self) -> tuple[int, int, int]:
        """``(sources, their text bytes, their stored bytes)``: what keeping one copy of
        each file costs."""
        s = sources.c
        row = self._conn.execute(sa.select(
            sa.func.count(), sa.func.coalesce(sa.func.sum(s.size), 0),
            sa.func.coalesce(sa.func.sum(sa.func.length(s.data)), 0))).one()
        return int(row[0]), int(row[1]), int(row[2])

    def written_since(self, revision: int) -> np.ndarray:
        """Ids of tasks that got vectors (of any method) after ``revision``: new tasks and
        tasks whose content was replaced."""
        import numpy as np

        q = sa.select(embeddings.c.task_id).where(embeddings.c.seq > revision).distinct()
        return np.array(sorted(self._conn.execute(q).scalars()), dtype=np.int64)

    def removed_since(self, revision: int) -> np.ndarray:
        """Ids of tasks whose vectors were dropped after ``revision`` (removed or replaced)."""
        import numpy as np

        q = sa.select(removals.c.task_id).where(removals.c.seq > revision).distinct()
        return np.array(sorted(self._conn.execute(q).scalars()), dtype=np.int64)

    def refs_of(self, task_id: int) -> dict[str, bool]:
        """The sub-tree IDs a task refers to, each with whether it was resolved."""
        s = subtree_refs.c
        q = sa.select(s.ref_id, s.resolved).where(s.task_id == task_id).order_by(s.ref_id)
        return {r[0]: bool(r[1]) for r in self._conn.execute(q)}

    def tasks_referring_to(self, ref_id: str, *, unresolved_only: bool = False) -> list[int]:
        """Ids of the tasks whose trees use ``<SubTree ID="ref_id">``, ascending."""
        s = subtree_refs.c
        q = sa.select(s.task_id).where(s.ref_id == ref_id).order_by(s.task_id)
        if unresolved_only:
            q = q.where(s.resolved.is_(False))
        return list(self._conn.execute(q).scalars())

    def tasks_referring_to_any(self, ref_ids: Collection[str]) -> list[int]:
        """Ids of the tasks whose trees use any of these sub-tree IDs, ascending."""
        s = subtree_refs.c
        found: set[int] = set()
        for chunk in _chunks(sorted(set(ref_ids)), self._chunk):
            q = sa.select(s.task_id).where(_in(self._conn, s.ref_id, chunk))
            found.update(self._conn.execute(q).scalars())
        return sorted(found)

    def unresolved_refs(self) -> list[str]:
        """Every sub-tree ID that some task uses and nothing resolved yet, sorted."""
        s = subtree_refs.c
        q = sa.select(s.ref_id).where(s.resolved.is_(False)).distinct().order_by(s.ref_id)
        return list(self._conn.execute(q).scalars())
