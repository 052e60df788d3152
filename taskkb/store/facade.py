"""The :class:`Store` facade and :func:`open_store`, with every public name of the store
package; ``taskkb.store`` re-exports them on first use (see its docstring)."""


from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Concatenate, ParamSpec, TypeVar

import sqlalchemy as sa
from sqlalchemy.engine import Engine

from taskkb.store.engine import (
    _WRITE,
    SQLITE_BUSY_TIMEOUT_MS,
    SQLITE_CACHE_KIB,
    SQLITE_CHECKPOINT_PAGES,
    _ensure_schema,
    _wrap_db_error,
    alembic_config,
    display_url,
    make_engine,
    migrations_dir,
    resolve_url,
    sqlite_file_of,
    upgrade,
)
from taskkb.store.reads import Reader
from taskkb.store.records import (
    STDIN_SOURCE,
    AddOutcome,
    EmbeddingRow,
    EmbeddingStats,
    ModelLike,
    Status,
    StoredModel,
    StoredTask,
    TaskRecord,
    TaskSummary,
    UpgradeResult,
)
from taskkb.store.schema import (
    NAMING_CONVENTION,
    SCHEMA_HEAD,
    embeddings,
    meta,
    metadata,
    models,
    removals,
    sources,
    subtree_refs,
    task_sources,
    tasks,
)
from taskkb.store.sql import _memoized as _memoized
from taskkb.store.summary import max_task_id
from taskkb.store.writes import Transaction

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "NAMING_CONVENTION",
    "SCHEMA_HEAD",
    "SQLITE_BUSY_TIMEOUT_MS",
    "SQLITE_CACHE_KIB",
    "SQLITE_CHECKPOINT_PAGES",
    "STDIN_SOURCE",
    "AddOutcome",
    "EmbeddingRow",
    "EmbeddingStats",
    "ModelLike",
    "Reader",
    "Status",
    "Store",
    "StoredModel",
    "StoredTask",
    "TaskRecord",
    "TaskSummary",
    "Transaction",
    "UpgradeResult",
    "alembic_config",
    "display_url",
    "embeddings",
    "make_engine",
    "meta",
    "metadata",
    "migrations_dir",
    "models",
    "open_store",
    "removals",
    "resolve_url",
    "sources",
    "subtree_refs",
    "task_sources",
    "tasks",
    "upgrade",
]

_P = ParamSpec("_P")
_R = TypeVar("_R")


def open_store(db: str | os.PathLike[str] | None = None, *, migrate: bool = True) -> Store:
    """Open (creating and migrating as needed) the store named by ``db``; see
    :func:`resolve_url`. With ``migrate=False`` a missing or old schema is an error."""
    url = resolve_url(db)
    engine = make_engine(url)
    try:
        _ensure_schema(engine, url, migrate)
    except sa.exc.SQLAlchemyError as exc:
        engine.dispose()
        raise _wrap_db_error(exc, url) from None
    except BaseException:
        engine.dispose()
        raise
    return Store(engine, url)


# -- the store ----------------------------------------------------------------------------


def _shortcut(
    method: Callable[..., _R], owner: str, run: Callable[..., _R]
) -> Callable[..., _R]:
    """Name ``run`` after ``method`` (for ``help()`` and tracebacks), pointing to ``owner``."""
    name = method.__name__
    run.__name__ = name
    run.__qualname__ = f"Store.{name}"
    # Profiles (cProfile keys by code object) and tracebacks then name the method, not "run".
    run.__code__ = run.__code__.replace(co_name=name, co_qualname=f"Store.{name}")
    run.__doc__ = f"See :meth:`{owner}.{name}`."
    run.__wrapped__ = method  # type: ignore[attr-defined]  # inspect.signature shows its own
    return run


def _read(method: Callable[Concatenate[Reader, _P], _R]) -> Callable[Concatenate[Store, _P], _R]:
    """A :class:`Store` shortcut: ``method`` in a snapshot of its own."""

    def run(self: Store, /, *args: _P.args, **kwargs: _P.kwargs) -> _R:
        with self.snapshot() as r:
            return method(r, *args, **kwargs)

    return _shortcut(method, "Reader", run)


def _write(
    method: Callable[Concatenate[Transaction, _P], _R],
) -> Callable[Concatenate[Store, _P], _R]:
    """A :class:`Store` shortcut: ``method`` in a transaction of its own."""

    def run(self: Store, /, *args: _P.args, **kwargs: _P.kwargs) -> _R:
        with self.transaction() as tx:
            return method(tx, *args, **kwargs)

    return _shortcut(method, "Transaction", run)


class _Checkpointer:
    """A thread that runs ``PRAGMA wal_checkpoint(PASSIVE)`` on request (see
    :meth:`Store.checkpoints_behind`); requests made while one runs make one more run."""

    def __init__(self, path: str) -> None:
        self._path = path
        self._wanted = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="taskkb-checkpoint",
                                        daemon=True)
        self._thread.start()

    def request(self) -> None:
        self._wanted.set()

    def stop(self) -> None:
        """Finish the checkpoint in progress (not one requested but not begun) and end."""
        self._stopping = True
        self._wanted.set()
        self._thread.join()

    def _run(self) -> None:
        import sqlite3
        from urllib.parse import quote

        # An error (the file gone, a disk full) is the next commit's or checkpoint's to
        # report, not this thread's: the log stays whole, and nothing is lost. The file is
        # opened read-write, never created ("mode=rw").
        with contextlib.suppress(sqlite3.Error):
            conn = sqlite3.connect(f"file:{quote(self._path)}?mode=rw", uri=True,
                                   isolation_level=None)
            try:
                while True:
                    self._wanted.wait()
                    self._wanted.clear()
                    if self._stopping:
                        return
                    # sqlite3 releases the GIL while SQLite copies.
                    with contextlib.suppress(sqlite3.Error):
                        conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            finally:
                conn.close()


class Store:
    """The database behind a knowledge base. Use :func:`open_store` to get one.

    Reads go through :meth:`snapshot` (or the shortcuts below, one snapshot each); writes go
    through :meth:`transaction`, all or nothing. The shortcut write methods each run in a
    transaction of their own.
    """

    def __init__(self, engine: Engine, url: str) -> None:
        self._engine = engine
        self._writer = engine.execution_options(**{_WRITE: True})
        self.url = url
        self._pinned = threading.local()  # .reader: this thread's pinned snapshot
        self._file = sqlite_file_of(engine)

    @property
    def dialect(self) -> str:
        """``"sqlite"``, ``"postgresql"``, ..."""
        return self._engine.dialect.name

    @property
    def max_task_id(self) -> int:
        """The largest id a task can have here: ids are 32-bit on PostgreSQL (``SERIAL``),
        64-bit on SQLite; a larger one names no task (and the driver refuses it)."""
        return max_task_id(self.dialect)

    def holds_id(self, task_id: int) -> bool:
        """Whether ``task_id`` is an id a task can have in this store (1 to
        :attr:`max_task_id`), so that it may be sent to the database at all (the reads and
        removals by id leave any other out themselves)."""
        return 1 <= task_id <= self.max_task_id

    @property
    def engine(self) -> Engine:
        """The SQLAlchemy engine (for tests and tools)."""
        return self._engine

    def close(self) -> None:
        """Release every pooled connection."""
        self._engine.dispose()

    @contextmanager
    def checkpoints_behind(self) -> Iterator[Callable[[], None]]:
        """SQLite: a function that asks a thread of the block's own to copy the committed
        write-ahead log into the database file, while the caller goes on (a bulk write calls
        it after each commit). The thread ends with the block, after the copy in progress.

        The copy is SQLite's ``PASSIVE`` checkpoint, on a connection of the thread's own:
        it takes no lock that a reader or the writer waits for, copies what no reader still
        needs, and what it leaves is copied later (by the next one, a commit past
        ``wal_autocheckpoint``, or the last connection's close). Without it, a large write's
        log is copied by those, with the writer waiting. On other databases, in memory and
        for SQLite URLs with options, the function does nothing."""
        if self._file is None:
            yield lambda: None
            return
        worker = _Checkpointer(self._file)
        try:
            yield worker.request
        finally:
            worker.stop()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({display_url(self.url)!r})"

    @contextmanager
    def snapshot(self) -> Iterator[Reader]:
        """A consistent read view (one read transaction) for several queries; inside
        :meth:`pinned`, the pinned one."""
        pinned = getattr(self._pinned, "reader", None)
        if pinned is not None:
            yield pinned
            return
        conn = self._engine.connect()
        if self.dialect == "postgresql":
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        try:
            with conn.begin():
                yield Reader(conn)
        finally:
            conn.close()

    @contextmanager
    def pinned(self) -> Iterator[Reader]:
        """One snapshot for every read this thread makes until the block ends (each
        :meth:`snapshot` and read shortcut in it is this one): a query's reads see one
        state of the store, in one read transaction rather than one each. Writes
        (:meth:`transaction`) are not part of it, and a pinned snapshot does not see them."""
        if getattr(self._pinned, "reader", None) is not None:
            yield self._pinned.reader
            return
        with self.snapshot() as reader:
            reader.stable = True
            self._pinned.reader = reader
            try:
                yield reader
            finally:
                self._pinned.reader = None

    @contextmanager
    def transaction(self) -> Iterator[Transaction]:
        """One write, all or nothing: commits when the block ends, rolls back on an error.

        Takes the store's writer lock and the next revision first; a block that changed
        nothing is rolled back, leaving the revision as it was.
        """
        with self._writer.connect() as conn:
            trans = conn.begin()
            try:
                if self.dialect == "postgresql":
                    # A write looks rows up by indexed keys only (content hashes, files, ids),
                    # in batches of a hundred: an index is always the plan. Without statistics
                    # (a new knowledge base, until autovacuum analyzes it, up to a minute
                    # later) PostgreSQL takes each value of x = ANY(array) to match 0.5 % of
                    # the rows, and scanned whole tables for each lookup; with statistics
                    # made while the tables were small, it did as they grew
                    # (docs/performance.md, 21 December, PostgreSQL's plans).
                    conn.exec_driver_sql("SET LOCAL enable_seqscan = off")
                seq = conn.execute(
                    sa.update(meta)
                    .where(meta.c.id == 1)
                    .values(revision=meta.c.revision + 1)
                    .returning(meta.c.revision)
                ).scalar_one()
                tx = Transaction(conn, int(seq))
                yield tx
                if tx.dirty:
                    tx.collect_sources()
            except BaseException:
                trans.rollback()
                raise
            if tx.dirty:
                trans.commit()
            else:
                trans.rollback()

    # -- shortcuts: reads (one snapshot each), the same signatures as Reader's --

    revision = _read(Reader.revision)
    count = _read(Reader.count)
    is_empty = _read(Reader.is_empty)
    get_task = _read(Reader.get_task)
    get_tasks = _read(Reader.get_tasks)
    get_task_summaries = _read(Reader.get_task_summaries)
    terms_row = _read(Reader.terms_row)
    find_summaries = _read(Reader.find_summaries)
    task_ids = _read(Reader.task_ids)
    find_tasks = _read(Reader.find_tasks)
    tasks_by_tree_id = _read(Reader.tasks_by_tree_id)
    ids_by_content_hash = _read(Reader.ids_by_content_hash)
    sources_of = _read(Reader.sources_of)
    models = _read(Reader.models)
    find_model = _read(Reader.find_model)
    embedding_stats = _read(Reader.embedding_stats)
    max_embedding_id = _read(Reader.max_embedding_id)
    source_stats = _read(Reader.source_stats)
    get_embeddings = _read(Reader.get_embeddings)
    removed_since = _read(Reader.removed_since)
    refs_of = _read(Reader.refs_of)
    tasks_referring_to = _read(Reader.tasks_referring_to)
    unresolved_refs = _read(Reader.unresolved_refs)

    def iter_embeddings(
        self,
        method: str,
        model_id: int,
        *,
        after_id: int = 0,
        since: int = 0,
        batch: int = 10_000,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """See :meth:`Reader.iter_embeddings`; all chunks come from one snapshot."""
        with self.snapshot() as r:
            yield from r.iter_embeddings(
                method, model_id, after_id=after_id, since=since, batch=batch
            )

    # -- shortcuts: writes (one transaction each), the same signatures as Transaction's --

    add_tasks = _write(Transaction.add_tasks)
    put_embeddings = _write(Transaction.put_embeddings)
    put_vectors = _write(Transaction.put_vectors)
    remove_task = _write(Transaction.remove_task)
    remove_tasks = _write(Transaction.remove_tasks)
    prune_source = _write(Transaction.prune_source)
    set_refs = _write(Transaction.set_refs)

    def get_or_create_model(self, identity: ModelLike) -> StoredModel:
        """See :meth:`Transaction.get_or_create_model` (no lock when it is known)."""
        with self.snapshot() as r:
            found = r.find_model(identity)
        if found is not None:
            return found
        with self.transaction() as tx:
            return tx.get_or_create_model(identity)
