"""The knowledge base: the one facade over reading, embedding, storing and searching trees.

>>> kb = KnowledgeBase("tasks.sqlite")                       # doctest: +SKIP
>>> kb.ingest(["corpus/train"]).stored                       # doctest: +SKIP
30
>>> [r.tree for r in kb.similar("corpus/test/cooking/c11_cut_apple.xml", k=3)]  # +SKIP

The database is the source of truth. Every FAISS index (one per method and model) is derived
from it and caught up before each query, so another process's writes are seen by the next
query. Ingestion writes a batch of files per transaction, all or nothing, so an interrupted
ingest leaves a consistent knowledge base and running it again finishes the job.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from taskkb.errors import TaskKBError
from taskkb.tree import Tree

if TYPE_CHECKING:
    from taskkb.encoders.identity import ModelIdentity
    from taskkb.ingestion import PreparedFile, PreparedTree
    from taskkb.lexical import LexicalIndex
    from taskkb.methods import EmbeddingMethod
    from taskkb.store import AddOutcome, Store, StoredTask, Transaction



from taskkb.kb.common import (
    BATCH_BYTES,
    COLLECT_EVERY,
    DEFAULT_BATCH,
    DEFAULT_SEARCH,
    LOOKAHEAD_FILES,
    MANIFEST_NAME,
    MAX_RESOLVE_ROUNDS,
    SEARCH_METHODS,
    TYPICAL_FILE_BYTES,
    IngestReport,
    _Pending,
    subtree_ids,
    unlink,
    unresolved_ids,
)
from taskkb.kb.indexes import IndexesMixin, _LiveIndex
from taskkb.kb.queries import QueriesMixin
from taskkb.ranking import Measure, Result, rank_hits


@contextlib.contextmanager
def _collector_paused() -> Iterator[Callable[[], None]]:
    """Python's cyclic garbage collector off during a bulk ingest, one young collection per
    batch instead.

    An ingest allocates millions of short-lived, acyclic objects (nodes, tuples, rows); the
    collector's automatic passes over them, and over the word model's vocabulary, cost a
    quarter of the ingest time. Reference counting still frees everything as usual.
    """
    import gc

    was_enabled = gc.isenabled()
    batches = 0

    def between_batches() -> None:
        nonlocal batches
        batches += 1
        if was_enabled and batches % COLLECT_EVERY == 0:
            gc.collect(1)  # the few cycles (a transaction's) are freed young

    gc.disable()
    try:
        yield between_batches
    finally:
        if was_enabled:
            gc.enable()


def _pending_of(
    batch: Sequence[tuple[PreparedFile, Mapping[str, ModelIdentity]]],
    labels: Mapping[str, Mapping[str, Any]], category: str | None, tags: tuple[str, ...],
    report: IngestReport,
) -> tuple[list[_Pending], dict[str, set[str]]]:
    """A batch of prepared files as the trees to write, with each file's category and tags
    (given, else from its manifest), and the tree IDs each read file now holds (the rest
    leave it); rejected files go into the report."""
    pending: list[_Pending] = []
    prune: dict[str, set[str]] = {}
    for got, models in batch:
        report.files += 1
        if got.error is not None:
            report.rejected.append({"file": got.name, "reason": got.error})
            continue
        label = labels.get(os.path.realpath(got.name)) if labels and got.has_path else None
        cat = category if category is not None else (label or {}).get("category")
        file_tags = tags or tuple((label or {}).get("tags", ()))
        for tree in got.trees:
            meta = {"main": tree.tree_id == got.main_tree_id, "format": got.format}
            pending.append(_Pending(tree, models, got.name, got.text, got.packed, cat,
                                    file_tags, meta))
        if got.has_path:
            prune[got.name] = {t.tree_id for t in got.trees}
    return pending, prune


class KnowledgeBase(IndexesMixin, QueriesMixin):
    """Behavior trees, their embeddings and the indexes over them.

    Args:
        db: a SQLite path or any SQLAlchemy URL (default: ``TASKKB_DB``, else the user data
            dir; see :func:`taskkb.store.resolve_url`).
        index_kind: ``"flat"`` (exact, default) or ``"hnsw"`` (approximate, for large bases).
        index_dir: where index files live (default: beside a SQLite file, else the user
            cache dir).
        methods: embedding methods by name, or ready method objects (for custom models).
        lazy: open the database on first use rather than now. An ingest then starts its
            worker processes before this process imports SQLAlchemy and opens the store
            (a third of a second the workers spend reading files). Not for a knowledge base
            that threads share before its first use.
    """

    def __init__(
        self,
        db: str | Path | None = None,
        *,
        index_kind: Literal["flat", "hnsw"] = "flat",
        index_dir: str | Path | None = None,
        methods: Mapping[str, EmbeddingMethod] | None = None,
        lazy: bool = False,
    ) -> None:
        if lazy and db is not None and "://" not in os.fspath(db):
            db = os.path.abspath(os.path.expanduser(os.fspath(db)))  # the cwd of now
        self._db = db
        self._store: Store | None = None
        if not lazy:
            self._open_store()
        self.index_kind = index_kind
        self._index_dir = Path(index_dir) if index_dir else None
        self._methods: dict[str, EmbeddingMethod] = dict(methods or {})
        self._indexes: dict[str, _LiveIndex] = {}
        self._model_ids: dict[str, int] = {}  # method -> its model's row (rows never change)
        self._lexical: dict[str, LexicalIndex] = {}

    @property
    def store(self) -> Store:
        """The store of this knowledge base (opened now if it was opened lazily)."""
        return self._store if self._store is not None else self._open_store()

    def _open_store(self) -> Store:
        from taskkb.store import open_store

        self._store = open_store(self._db)
        return self._store

    def close(self) -> None:
        """Release the database connections."""
        if self._store is not None:
            self._store.close()

    def __enter__(self) -> KnowledgeBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- methods and models ------------------------------------------------------------

    def method(self, name: str) -> EmbeddingMethod:
        """The embedding method of this name (loaded once)."""
        if name not in self._methods:
            from taskkb.methods import get_method

            self._methods[name] = get_method(name)
        return self._methods[name]

    # -- reading files -----------------------------------------------------------------

    # -- writing -----------------------------------------------------------------------

    def _method_map(self, methods: Sequence[str]) -> dict[str, EmbeddingMethod]:
        return {name: self.method(name) for name in methods}

    def add(
        self,
        tree: Tree,
        *,
        source: str = "-",
        category: str | None = None,
        tags: Iterable[str] = (),
        meta: Mapping[str, Any] | None = None,
        source_xml: str | None = None,
        methods: Sequence[str] = ("word",),
    ) -> AddOutcome:
        """Store one tree (resolving its sub-trees against the knowledge base) and embed it."""
        return self.add_many([(tree, source, source_xml)], category=category, tags=tags,
                             metas=[meta or {}], methods=methods)[0]

    def add_many(
        self,
        items: Sequence[tuple[Tree, str, str | None]],
        *,
        category: str | None = None,
        tags: Iterable[str] = (),
        metas: Sequence[Mapping[str, Any]] | None = None,
        methods: Sequence[str] = ("word",),
    ) -> list[AddOutcome]:
        """Store many trees in one transaction, embedded in one batch: ``(tree, source
        label, source text)`` each (what a server receives as uploads). One revision for
        all of them, so readers catch their indexes up once, not once per tree."""
        from taskkb.ingestion import prepare_trees

        if not items:
            return []
        prepared, models = prepare_trees([t for t, _, _ in items], self._method_map(methods))
        tags = tuple(tags)
        pending = [
            _Pending(p, models, source, text, None, category, tags,
                     dict(metas[i]) if metas is not None else {})
            for i, (p, (_, source, text)) in enumerate(zip(prepared, items, strict=True))
        ]
        report = IngestReport()
        with self.store.transaction() as tx:
            outcomes = self._write_batch(tx, pending, methods, report, prune={})
        return outcomes

    def ingest(
        self,
        inputs: Iterable[str],
        *,
        category: str | None = None,
        tags: Iterable[str] = (),
        methods: Sequence[str] = ("word",),
        batch_size: int | None = None,
        jobs: int | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> IngestReport:
        """Read files, directories (recursive), globs or ``-`` and store every tree in them.

        Each batch of ``batch_size`` files is one transaction; a bad file is reported and
        skipped. By default a batch is :data:`DEFAULT_BATCH` files, or fewer when they are
        large: about :data:`BATCH_BYTES` of input, so that memory is bounded by the trees of a
        batch whatever the number of trees per file. A ``manifest.json`` at the top of an
        ingested directory (as in the bundled corpus) gives each listed file's category and
        tags (its ``split``); ``category`` and ``tags`` given here win over it. ``jobs``
        worker processes read and embed the files beside this one (``None``: one per CPU
        for a large ingest; 0: none; see :mod:`taskkb.ingestion`).
        """
        from taskkb.ingestion import DEFAULT_CHUNK, prepared_chunks
        from taskkb.sources import Source, expand, mean_file_bytes

        if batch_size is not None and batch_size < 1:
            raise TaskKBError("batch size must be at least 1")
        if jobs is not None and jobs < 0:
            raise TaskKBError("jobs must be 0 (no worker processes) or more")
        inputs = list(inputs)
        labels = _manifest_labels(inputs)
        # The files are read as they are found: only the first LOOKAHEAD_FILES are held, to
        # size the batches and the workers (nothing grows with the number of files).
        found = expand(inputs)
        head = list(itertools.islice(found, LOOKAHEAD_FILES))
        sources: Iterable[Source] = (head if len(head) < LOOKAHEAD_FILES
                                     else itertools.chain(head, found))
        report = IngestReport()
        tags = tuple(tags)
        file_bytes = mean_file_bytes(head)
        if batch_size is None:
            batch_size = max(1, min(DEFAULT_BATCH, int(BATCH_BYTES // max(file_bytes, 1.0))))
        # More files than the look-ahead: a large ingest, whatever their size.
        work = (int(len(head) * file_bytes / TYPICAL_FILE_BYTES) if sources is head
                else sys.maxsize // 2)
        chunks = prepared_chunks(sources, self._method_map(methods), jobs=jobs,
                                 chunk_size=min(batch_size, DEFAULT_CHUNK), ahead=batch_size,
                                 work=work)
        files = ((got, chunk.models) for chunk in chunks for got in chunk.files)
        # The checkpoint thread lives for this call only: it ends before the next ingest
        # forks its workers (and it copies the log while the index is made, below).
        behind = contextlib.ExitStack()
        checkpoint: Callable[[], None] | None = None
        with behind:
            # closing(): the worker processes end with the last batch, not when the
            # generator is garbage-collected (and at once on an error).
            with contextlib.closing(chunks), _collector_paused() as between_batches:
                while batch := list(itertools.islice(files, batch_size)):
                    pending, prune = _pending_of(batch, labels, category, tags, report)
                    if pending or prune:
                        with self.store.transaction() as tx:
                            self._write_batch(tx, pending, methods, report, prune)
                        if checkpoint is None:
                            checkpoint = behind.enter_context(self.store.checkpoints_behind())
                            # The index is made once every batch is written: FAISS is imported
                            # after the first, while any workers go on reading.
                            from taskkb.index import load_faiss

                            load_faiss()
                        checkpoint()
                    between_batches()
                    if progress is not None:
                        progress(len(batch))
            report.unresolved = self.store.unresolved_refs()
            for name in methods:
                self.sync_index(name, save=True)
            # Always, even when nothing changed: a re-run of an ingest killed after its last
            # batch but before this merge finds only duplicates, and must still finish the
            # merge (a cheap revision check when the lexical indexes are current).
            self.sync_lexical_if_built()
        return report

    def _library(self, tx: Transaction, wanted: set[str], batch: Mapping[str, Tree]) -> dict:
        """Definitions for sub-tree IDs: this batch's trees first, then the stored ones."""
        library: dict[str, Tree] = {}
        for ref in wanted:
            if ref in batch:
                library[ref] = batch[ref]
                continue
            stored = tx.tasks_by_tree_id(ref)
            if stored:
                library[ref] = stored[-1].tree()  # the newest definition
        return library

    def _link_batch(self, tx: Transaction, pending: list[_Pending], methods: Sequence[str]
                    ) -> None:
        """Link the batch's unresolved sub-tree references to definitions in the batch or
        the store; a tree that changed this way is prepared again (here)."""
        from taskkb.formats import resolve_subtrees
        from taskkb.ingestion import prepare_trees

        wanted = set().union(*(p.prepared.unresolved for p in pending)) if pending else set()
        if not wanted:
            return
        batch_defs: dict[str, Tree] = {}
        for p in pending:
            if p.prepared.tree_id in wanted and p.prepared.tree_id not in batch_defs:
                batch_defs[p.prepared.tree_id] = p.prepared.get_tree()
        library = self._library(tx, wanted, batch_defs)
        users = [p for p in pending if not p.prepared.unresolved.isdisjoint(library)]
        if not users:
            return
        linked = resolve_subtrees([p.prepared.get_tree() for p in users], library).trees
        again, models = prepare_trees(list(linked), self._method_map(methods))
        for p, prepared in zip(users, again, strict=True):
            p.prepared, p.models = prepared, models

    def _write_batch(
        self,
        tx: Transaction,
        pending: list[_Pending],
        methods: Sequence[str],
        report: IngestReport,
        prune: Mapping[str, set[str]],
    ) -> list[AddOutcome]:
        from taskkb.store import TaskRecord

        self._link_batch(tx, pending, methods)
        records = [
            TaskRecord(p.prepared.tree_id, p.source, p.prepared.canonical_json,
                       p.prepared.content_hash, p.source_xml, p.category, p.tags, p.meta,
                       p.prepared.packed_json, p.packed_source)
            for p in pending
        ]
        outcomes, removed = tx.add_files(records, prune)
        report.removed += len(removed)
        fresh: list[tuple[int, PreparedTree, Mapping[str, ModelIdentity]]] = []
        for p, outcome in zip(pending, outcomes, strict=True):
            if outcome.status == "duplicate":
                report.duplicates += 1
                continue
            if outcome.status == "updated":
                report.updated += 1
            else:
                report.stored += 1
            fresh.append((outcome.task_id, p.prepared, p.models))
        self._store_prepared(tx, fresh, methods)
        report.reembedded += self._update_dependents(tx, fresh, methods)
        return outcomes

    def _store_prepared(
        self,
        tx: Transaction,
        items: Sequence[tuple[int, PreparedTree, Mapping[str, ModelIdentity]]],
        methods: Sequence[str],
    ) -> None:
        """The vectors of every method and the sub-tree references of freshly written tasks."""
        import numpy as np

        if not items:
            return
        for name in methods:
            groups: dict[ModelIdentity, tuple[list[int], list[bytes]]] = {}
            for task_id, prepared, models in items:
                ids, rows = groups.setdefault(models[name], ([], []))
                ids.append(task_id)
                rows.append(prepared.vectors[name])
            for identity, (ids, rows) in groups.items():
                model = tx.get_or_create_model(identity)
                vectors = np.frombuffer(b"".join(rows), dtype="<f4").reshape(len(ids), -1)
                tx.put_vectors(name, model.id, ids, vectors)
        tx.set_refs_many({task_id: prepared.refs for task_id, prepared, _ in items})

    def _update_dependents(
        self,
        tx: Transaction,
        fresh: Sequence[tuple[int, PreparedTree, Mapping[str, ModelIdentity]]],
        methods: Sequence[str],
    ) -> int:
        """Re-link and re-embed stored tasks that use a tree this batch (re)defined.

        Transitively: a task whose content changed this way is itself a new definition for
        the tasks that use it, up to ``MAX_RESOLVE_ROUNDS`` levels.
        """
        from taskkb.ingestion import prepare_trees

        touched = 0
        done = {task_id for task_id, _, _ in fresh}
        defined = {prepared.tree_id: prepared for _, prepared, _ in fresh}
        for _ in range(MAX_RESOLVE_ROUNDS):
            users = set(tx.tasks_referring_to_any(defined)) - done if defined else set()
            if not users:
                break
            trees = {tree_id: prepared.get_tree() for tree_id, prepared in defined.items()}
            # A task whose own file defines X keeps that X (BehaviorTree.CPP links a file's
            # references to its own trees first): only the others are re-linked.
            own = tx.own_definitions(users, trees)
            relinked: list[tuple[StoredTask, Tree]] = []
            for task in tx.get_tasks(sorted(users)):
                old = task.tree()
                stale = (subtree_ids(old) & set(trees)) - own.get(task.id, set())
                if stale:
                    relinked.append((task, Tree(old.id, unlink(old.root, stale))))
            if not relinked:
                break
            linked = self._resolve(tx, [t for _, t in relinked], trees)
            # Prepared once: the canonical JSON and hash written are those of the vectors.
            again, models = prepare_trees(linked, self._method_map(methods))
            items: list[tuple[int, PreparedTree, Mapping[str, ModelIdentity]]] = []
            for (task, _), p in zip(relinked, again, strict=True):
                done.add(task.id)
                outcome = tx.replace_content(task.id, p.canonical_json, p.content_hash)
                if outcome.status == "updated":
                    items.append((outcome.task_id, p, models))
            self._store_prepared(tx, items, methods)
            touched += len(items)
            defined = {p.tree_id: p for _, p, _ in items}
        return touched

    def _resolve(self, tx: Transaction, trees: list[Tree], batch: Mapping[str, Tree]
                 ) -> list[Tree]:
        from taskkb.formats import resolve_subtrees

        wanted = set().union(*(unresolved_ids(t) for t in trees)) if trees else set()
        if not wanted:
            return trees
        library = self._library(tx, wanted, batch)
        if not library:
            return trees
        return list(resolve_subtrees(trees, library).trees)

    def remove(self, task_id: int) -> bool:
        """Delete a task (its vectors go with it); False when there was none."""
        return self.store.remove_task(task_id)

    def remove_many(self, task_ids: Iterable[int]) -> list[int]:
        """Delete tasks in one transaction, all or nothing (a process killed in the middle
        removed none of them); returns the ids that were there."""
        return self.store.remove_tasks(list(task_ids))

    # -- reading -----------------------------------------------------------------------

    def get(self, task_id: int) -> StoredTask:
        """A stored task by id; an unknown id is the user's mistake."""
        task = self.store.get_task(task_id)
        if task is None:
            raise TaskKBError(f"no task with id {task_id} in {self.store!r}")
        return task

    def source_of(self, task_id: int, *, whole_file: bool = False) -> str | None:
        """The source a stored task was read from: its own ``<BehaviorTree>`` element as
        written (comments kept), or the whole file (``whole_file``, or when the file is not
        XML); None when it was stored without one."""
        from taskkb.formats.markup import tree_element

        task = self.get(task_id)
        text = task.source_xml
        if text is None or whole_file:
            return text
        return tree_element(text, task.tree_id) or text

    def count(self) -> int:
        """Number of stored tasks."""
        return self.store.count()


def _manifest_labels(inputs: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Category and tags per file from a ``manifest.json`` at the top of an input directory."""
    labels: dict[str, dict[str, Any]] = {}
    found: dict[Path, Path | None] = {}  # directory -> the manifest that covers it
    read: set[Path] = set()

    def manifest_for(directory: Path) -> Path | None:
        if directory not in found:
            candidate = directory / MANIFEST_NAME
            if candidate.is_file():
                found[directory] = candidate
            else:
                parent = directory.parent
                found[directory] = None if parent == directory else manifest_for(parent)
        return found[directory]

    for item in inputs:
        top = Path(item)
        manifest = manifest_for(top if top.is_dir() else top.parent)
        if manifest is None or manifest in read:
            continue
        read.add(manifest)
        base = manifest.parent
        try:
            data = json.loads(manifest.read_text(encoding="utf-8"))
            entries = data["files"] if isinstance(data, dict) else data
            for entry in entries:
                path = (base / entry["path"]).resolve()
                tags = [entry["split"]] if entry.get("split") else []
                labels[str(path)] = {"category": entry.get("category"), "tags": tags}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise TaskKBError(f"{manifest}: not a taskkb corpus manifest ({exc})") from None
    return labels


__all__ = [
    "DEFAULT_SEARCH",
    "SEARCH_METHODS",
    "IngestReport",
    "KnowledgeBase",
    "Measure",
    "Result",
    "rank_hits",
    "subtree_ids",
    "unlink",
    "unresolved_ids",
]
