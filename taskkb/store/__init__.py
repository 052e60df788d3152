"""The persistent store: tasks, embeddings, models and sub-tree references in SQL.

Any SQLAlchemy URL works; the default is one SQLite file (see :func:`resolve_url`). The schema
is owned by the Alembic migrations shipped as ``taskkb.migrations`` (top-level ``migrations/``
in a checkout); :func:`open_store` applies them on first use and :func:`upgrade` on demand.

The store is thin: it keeps what the knowledge base computes (trees as canonical JSON, vectors
as float32 bytes) and knows nothing about embedding. Written with SQLAlchemy Core rather than
the ORM because everything here moves in batches (``executemany``, keyset pages of blobs
read straight into numpy); an identity map and unit of work would only add per-row cost, and
the public API is plain frozen dataclasses either way.

Content is stored once (``tasks.content_hash`` is unique); ``task_sources`` records every
(file, tree ID) that holds it. Re-reading a file whose tree changed moves that key to the new
content; the old task is updated in place, or deleted, only when nothing else holds it.

Catching up (for an index): ``iter_embeddings(..., since=rev)`` gives every vector written
after revision ``rev`` (new tasks, and tasks whose vectors were replaced), and
``removed_since(rev)`` every task whose vectors were dropped (removed, or content replaced).
Remove the latter and the ids of the former, then add the former.

Writers. Every write runs in a :meth:`Store.transaction`, which first takes the store's
writer lock and bumps the one-row ``meta.revision`` counter (``BEGIN IMMEDIATE`` on SQLite,
the ``meta`` row lock on other databases), so concurrent writers are serialised and each
write sees the others' committed rows. A transaction that changed nothing is rolled back, so
the revision counts only real changes. Rows written by a transaction carry its revision in
``seq`` (embeddings, removals), so comparing :meth:`Store.revision` with an index manifest's is
the one cheap query that tells whether any process wrote since.

The package, by responsibility: :mod:`~taskkb.store.schema` (tables, ``SCHEMA_HEAD``),
:mod:`~taskkb.store.records` (the dataclasses), :mod:`~taskkb.store.engine` (URLs, engines,
migrations), :mod:`~taskkb.store.sql` (shared SQL helpers), :mod:`~taskkb.store.reads`
(:class:`Reader`), :mod:`~taskkb.store.writes` (:class:`Transaction`, in parts: task rows,
source texts, vectors); :mod:`~taskkb.store.packing` (how text is compressed and named),
:mod:`~taskkb.store.facade` (:class:`Store`, :func:`open_store`). This module re-exports
every public name lazily, so ``from taskkb.store import X`` works for every name, while
``taskkb.store.packing`` loads without SQLAlchemy (the read-only fast path of
:mod:`taskkb.quick` uses it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from taskkb.store.facade import (
        NAMING_CONVENTION,
        SCHEMA_HEAD,
        SQLITE_BUSY_TIMEOUT_MS,
        SQLITE_CACHE_KIB,
        SQLITE_CHECKPOINT_PAGES,
        STDIN_SOURCE,
        AddOutcome,
        EmbeddingRow,
        EmbeddingStats,
        ModelLike,
        Reader,
        Status,
        Store,
        StoredModel,
        StoredTask,
        TaskRecord,
        TaskSummary,
        Transaction,
        UpgradeResult,
        alembic_config,
        display_url,
        embeddings,
        make_engine,
        meta,
        metadata,
        migrations_dir,
        models,
        open_store,
        removals,
        resolve_url,
        sources,
        subtree_refs,
        task_sources,
        tasks,
        upgrade,
    )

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


def __getattr__(name: str) -> Any:
    """The facade's names, imported on first use."""
    import importlib

    if name.startswith("__"):
        raise AttributeError(name)
    facade = importlib.import_module("taskkb.store.facade")
    try:
        value = getattr(facade, name)
    except AttributeError:
        raise AttributeError(f"module 'taskkb.store' has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
