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
import hashlib
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from taskkb.errors import TaskKBError
from taskkb.tree import Kind, Node, Tree

if TYPE_CHECKING:
    import numpy as np

    from taskkb.encoders.identity import ModelIdentity
    from taskkb.index import VectorIndex
    from taskkb.ingestion import PreparedTree
    from taskkb.lexical import LexicalIndex, QueryVector
    from taskkb.methods import EmbeddingMethod
    from taskkb.store import AddOutcome, Store, StoredTask, Transaction

Measure = Literal["angular", "magnitude"]
SEARCH_METHODS = ("hybrid", "lexical", "word", "sentence", "typed")
"""What ``similar`` accepts: the paper's dense methods, the lexical index, or both fused."""
DEFAULT_SEARCH = "word"
DENSE_FOR_HYBRID = "word"
MANIFEST_NAME = "manifest.json"
DEFAULT_BATCH = 1000
# How many angular neighbours the magnitude measure re-ranks, per answer wanted.
RERANK_POOL = 5
MAX_RESOLVE_ROUNDS = 16
COLLECT_EVERY = 16  # batches between two young garbage collections during an ingest


@dataclass(frozen=True)
class Result:
    """One answer of :meth:`KnowledgeBase.similar`.

    ``score`` is the measure asked for: angular similarity (Eq. 4) by default, magnitude
    similarity (Eq. 5) with ``measure="magnitude"``; for ``method="hybrid"`` the fused score
    (:mod:`taskkb.hybrid`), for ``"lexical"`` the TF-IDF cosine. ``angular`` and
    ``magnitude`` are the dense method's (``magnitude`` is None for ``"lexical"``, which has
    no dense vector). ``explain`` (with ``explain=True``) says why the task came back: the
    terms, actions and sub-trees query and task share, and each signal's score and rank.
    """

    rank: int
    id: int
    tree: str
    category: str | None
    score: float
    angular: float
    magnitude: float | None
    source: str
    explain: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        """The task's name: its tree ID."""
        return self.tree

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``rank, id, tree, category, score`` (and the rest)."""
        return asdict(self)


@dataclass
class IngestReport:
    """What an ingest did (see ``taskkb ingest --json``)."""

    files: int = 0
    stored: int = 0
    duplicates: int = 0
    updated: int = 0
    rejected: list[dict[str, str]] = field(default_factory=list)
    unresolved: list[str] = field(default_factory=list)
    reembedded: int = 0
    removed: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return asdict(self)


@dataclass
class _Pending:
    """A tree read in this batch, on its way to the store."""

    prepared: PreparedTree
    models: Mapping[str, ModelIdentity]  # the model of each of ``prepared``'s vectors
    source: str
    source_xml: str | None
    category: str | None
    tags: tuple[str, ...]
    meta: dict[str, Any]


@dataclass
class _LiveIndex:
    """An index held in memory with the store revision it reflects."""

    index: VectorIndex
    revision: int
    model_id: int
    path: Path | None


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


def unresolved_ids(tree: Tree) -> set[str]:
    """IDs of the tree's ``SubTree`` leaves that no definition was linked to."""
    return {n.id for _, n in tree.walk() if n.kind is Kind.SUBTREE and not n.children}


def subtree_ids(tree: Tree) -> set[str]:
    """IDs of every ``SubTree`` reference in the tree, linked or not."""
    return {n.id for _, n in tree.walk() if n.kind is Kind.SUBTREE}


def unlink(node: Node, ids: set[str]) -> Node:
    """The node with the ``SubTree`` references to ``ids`` turned back into leaves."""
    if node.kind is Kind.SUBTREE and node.id in ids:
        return node.with_children(())
    if not node.children:
        return node
    kids = tuple(unlink(c, ids) for c in node.children)
    if all(a is b for a, b in zip(kids, node.children, strict=True)):
        return node
    return node.with_children(kids)


class KnowledgeBase:
    """Behavior trees, their embeddings and the indexes over them.

    Args:
        db: a SQLite path or any SQLAlchemy URL (default: ``TASKKB_DB``, else the user data
            dir; see :func:`taskkb.store.resolve_url`).
        index_kind: ``"flat"`` (exact, default) or ``"hnsw"`` (approximate, for large bases).
        index_dir: where index files live (default: beside a SQLite file, else the user
            cache dir).
        methods: embedding methods by name, or ready method objects (for custom models).
    """

    def __init__(
        self,
        db: str | Path | None = None,
        *,
        index_kind: Literal["flat", "hnsw"] = "flat",
        index_dir: str | Path | None = None,
        methods: Mapping[str, EmbeddingMethod] | None = None,
    ) -> None:
        from taskkb.store import open_store

        self.store: Store = open_store(db)
        self.index_kind = index_kind
        self._index_dir = Path(index_dir) if index_dir else None
        self._methods: dict[str, EmbeddingMethod] = dict(methods or {})
        self._indexes: dict[str, _LiveIndex] = {}
        self._lexical: LexicalIndex | None = None

    def close(self) -> None:
        """Release the database connections."""
        self.store.close()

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
        from taskkb.ingestion import prepare_trees

        prepared, models = prepare_trees([tree], self._method_map(methods))
        pending = _Pending(prepared[0], models, source, source_xml, category, tuple(tags),
                           dict(meta or {}))
        report = IngestReport()
        with self.store.transaction() as tx:
            outcomes = self._write_batch(tx, [pending], methods, report, prune={})
        return outcomes[0]

    def ingest(
        self,
        inputs: Iterable[str],
        *,
        category: str | None = None,
        tags: Iterable[str] = (),
        methods: Sequence[str] = ("word",),
        batch_size: int = DEFAULT_BATCH,
        jobs: int | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> IngestReport:
        """Read files, directories (recursive), globs or ``-`` and store every tree in them.

        Each batch of ``batch_size`` files is one transaction; a bad file is reported and
        skipped. A ``manifest.json`` at the top of an ingested directory (as in the bundled
        corpus) gives each listed file's category and tags (its ``split``); ``category`` and
        ``tags`` given here win over it. ``jobs`` worker processes read and embed the files
        beside this one (``None``: one per CPU for a large ingest; 0: none; see
        :mod:`taskkb.ingestion`).
        """
        from taskkb.ingestion import DEFAULT_CHUNK, prepared_chunks
        from taskkb.sources import expand

        if batch_size < 1:
            raise TaskKBError("batch size must be at least 1")
        if jobs is not None and jobs < 0:
            raise TaskKBError("jobs must be 0 (no worker processes) or more")
        inputs = list(inputs)
        labels = _manifest_labels(inputs)
        sources = list(expand(inputs))
        report = IngestReport()
        tags = tuple(tags)
        chunks = prepared_chunks(sources, self._method_map(methods), jobs=jobs,
                                 chunk_size=min(batch_size, DEFAULT_CHUNK), ahead=batch_size)
        files = ((got, chunk.models) for chunk in chunks for got in chunk.files)
        # closing(): the worker processes end with the last batch, not when the generator
        # is garbage-collected (and at once on an error).
        with contextlib.closing(chunks), _collector_paused() as between_batches:
            for start in range(0, len(sources), batch_size):
                chunk_sources = sources[start : start + batch_size]
                pending: list[_Pending] = []
                prune: dict[str, set[str]] = {}
                for src in chunk_sources:
                    got, models = next(files)
                    report.files += 1
                    if got.error is not None:
                        report.rejected.append({"file": got.name, "reason": got.error})
                        continue
                    label = (labels.get(os.path.realpath(src.path)) if labels and src.path
                             else None)
                    cat = category if category is not None else (label or {}).get("category")
                    file_tags = tags or tuple((label or {}).get("tags", ()))
                    for tree in got.trees:
                        meta = {"main": tree.tree_id == got.main_tree_id, "format": got.format}
                        pending.append(_Pending(tree, models, got.name, got.text, cat,
                                                file_tags, meta))
                    if got.has_path:
                        prune[got.name] = {t.tree_id for t in got.trees}
                if pending or prune:
                    with self.store.transaction() as tx:
                        self._write_batch(tx, pending, methods, report, prune)
                between_batches()
                if progress is not None:
                    progress(len(chunk_sources))
        report.unresolved = self.store.unresolved_refs()
        for name in methods:
            self.sync_index(name, save=True)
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
                       p.prepared.content_hash, p.source_xml, p.category, p.tags, p.meta)
            for p in pending
        ]
        outcomes = tx.add_tasks(records)
        if prune:
            report.removed += len(tx.prune_sources(prune))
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
            relinked: list[tuple[StoredTask, Tree]] = []
            for task in tx.get_tasks(sorted(users)):
                old = task.tree()
                stale = subtree_ids(old) & set(trees)
                relinked.append((task, Tree(old.id, unlink(old.root, stale))))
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

    # -- reading -----------------------------------------------------------------------

    def get(self, task_id: int) -> StoredTask:
        """A stored task by id; an unknown id is the user's mistake."""
        task = self.store.get_task(task_id)
        if task is None:
            raise TaskKBError(f"no task with id {task_id} in {self.store!r}")
        return task

    def count(self) -> int:
        """Number of stored tasks."""
        return self.store.count()

    # -- indexes -----------------------------------------------------------------------

    def _index_path(self, name: str, model_name: str, checksum: str) -> Path | None:
        from taskkb.location import index_dir_of, index_file

        if self._index_dir is not None:
            base = self._index_dir
        else:
            from sqlalchemy.engine import make_url

            url = make_url(self.store.url)
            if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
                base = index_dir_of(Path(url.database))
            elif url.get_backend_name() == "sqlite":
                return None  # in-memory database: in-memory index
            else:
                import platformdirs

                digest = hashlib.sha256(self.store.url.encode()).hexdigest()[:16]
                base = Path(platformdirs.user_cache_dir("taskkb")) / "indexes" / digest
        return index_file(base, name, model_name, checksum, self.index_kind)

    def sync_index(self, name: str = "word", *, save: bool = False) -> VectorIndex:
        """The index of a method, caught up with the store (any process's writes)."""
        from taskkb.index import Manifest, VectorIndex

        method = self.method(name)
        identity = method.identity
        live = self._indexes.get(name)
        revision = self.store.revision()
        if live is not None and live.revision == revision:
            return live.index
        model = self.store.get_or_create_model(identity)
        path = self._index_path(name, identity.name, identity.checksum)
        model_key = f"{identity.name}:{identity.dim}:{identity.checksum}"
        if live is None and path is not None and path.exists():
            try:
                index, manifest = VectorIndex.load(path)
                if (manifest.method, manifest.model, manifest.kind) == (
                    name, model_key, self.index_kind
                ):
                    live = _LiveIndex(index, manifest.revision, model.id, path)
            except ValueError:
                live = None  # unreadable or truncated: rebuilt below
        changed = False
        if live is not None and live.revision != revision:
            changed = self._catch_up(live, name)
        if live is None:
            live = self._rebuild(name, model.id, identity.dim, path)
            changed = True
        self._indexes[name] = live
        if (save or changed) and path is not None:
            manifest = Manifest(self.index_kind, name, model_key, identity.dim,
                                len(live.index), live.index.max_id, live.revision)
            # A read-only location: the index stays in memory; nothing is lost.
            with contextlib.suppress(OSError):
                live.index.save(path, manifest)
        return live.index

    def vectors(self, name: str = "word") -> tuple[np.ndarray, np.ndarray]:
        """Every stored vector of a method: ``(task ids, (n, dim) float32)``."""
        import numpy as np

        model = self.store.get_or_create_model(self.method(name).identity)
        ids, chunks = [], []
        for chunk_ids, chunk in self.store.iter_embeddings(name, model.id):
            ids.append(chunk_ids)
            chunks.append(chunk)
        if not ids:
            raise TaskKBError(f"the knowledge base has no {name!r} vectors yet")
        return np.concatenate(ids), np.vstack(chunks)

    def rebuild_index(self, name: str = "word") -> VectorIndex:
        """Throw the index of a method away and build it again from the database."""
        self._indexes.pop(name, None)
        identity = self.method(name).identity
        path = self._index_path(name, identity.name, identity.checksum)
        if path is not None:
            path.unlink(missing_ok=True)
        return self.sync_index(name, save=True)

    def check_index(self, name: str = "word") -> dict[str, Any]:
        """Compare a method's index file with the database, changing nothing."""
        from taskkb.index import VectorIndex

        identity = self.method(name).identity
        path = self._index_path(name, identity.name, identity.checksum)
        with self.store.snapshot() as r:
            model = r.find_model(identity)
            stored = r.embedding_stats(name, model.id).count if model else 0
        out: dict[str, Any] = {"method": name, "model": identity.name, "path": str(path),
                               "vectors_in_db": stored, "revision_db": self.store.revision(),
                               "vectors_in_index": None, "revision_index": None}
        if path is None or not path.exists():
            out["status"] = "missing"
            return out
        try:
            index, manifest = VectorIndex.load(path)
        except ValueError as exc:
            out["status"] = f"unreadable ({exc})"
            return out
        out["vectors_in_index"] = len(index)
        out["revision_index"] = manifest.revision
        model_key = f"{identity.name}:{identity.dim}:{identity.checksum}"
        if manifest.model != model_key or manifest.kind != self.index_kind:
            out["status"] = "other model or kind"
        elif manifest.revision != out["revision_db"] or len(index) != stored:
            out["status"] = "behind the database"
        else:
            out["status"] = "ok"
        return out

    def _rebuild(self, name: str, model_id: int, dim: int, path: Path | None) -> _LiveIndex:
        from taskkb.index import VectorIndex

        index = VectorIndex(dim, self.index_kind)
        with self.store.snapshot() as r:
            revision = r.revision()
            for ids, vectors in r.iter_embeddings(name, model_id):
                index.add(ids, vectors)
        return _LiveIndex(index, revision, model_id, path)

    def _catch_up(self, live: _LiveIndex, name: str) -> bool:
        """Apply the store's changes since the index's revision; rebuild when that fails."""
        index = live.index
        with self.store.snapshot() as r:
            revision = r.revision()
            gone = r.removed_since(live.revision)
            chunks = list(r.iter_embeddings(name, live.model_id, since=live.revision))
            expected = r.embedding_stats(name, live.model_id).count
        import numpy as np

        stale = np.concatenate([gone, *(ids for ids, _ in chunks)]) if chunks else gone
        present = [i for i in set(stale.tolist()) if i in index]
        if present and not index.remove(present):
            rebuilt = self._rebuild(name, live.model_id, index.dim, live.path)
            live.index, live.revision = rebuilt.index, rebuilt.revision
            return True
        for ids, vectors in chunks:
            index.add(ids, vectors)
        live.revision = revision
        if len(index) != expected:  # anything unexpected: the store is the truth
            rebuilt = self._rebuild(name, live.model_id, index.dim, live.path)
            live.index, live.revision = rebuilt.index, rebuilt.revision
        return True

    # -- the lexical index --------------------------------------------------------------

    def _lexical_path(self) -> Path | None:
        from taskkb.fields import FIELDS_VERSION

        word = self._index_path("word", "x", "x" * 12)  # the index directory, or None
        return None if word is None else word.parent / f"lexical-v{FIELDS_VERSION}.idx"

    def sync_lexical(self, *, save: bool = False) -> LexicalIndex:
        """The lexical index, caught up with the store (any process's writes)."""
        from taskkb.lexical import LexicalIndex

        revision = self.store.revision()
        live = self._lexical
        if live is not None and live.revision == revision:
            return live
        path = self._lexical_path()
        if live is None and path is not None and path.exists():
            try:
                live = LexicalIndex.load(path)
            except ValueError:
                live = None  # unreadable or truncated: rebuilt below
        changed = False
        if live is not None and live.revision != revision:
            live, changed = self._lexical_catch_up(live), True
        if live is None:
            live, changed = self._lexical_build(), True
        self._lexical = live
        if (save or changed) and path is not None:
            with contextlib.suppress(OSError):  # a read-only location: kept in memory
                live.save(path)
        return live

    def _lexical_docs(self, r: Any, task_ids: Sequence[int] | None = None
                      ) -> Iterator[tuple[int, Mapping[str, float]]]:
        from taskkb.fields import stored_terms

        for page in r.text_rows(task_ids):
            for task_id, tree_id, canonical, xml, is_main in page:
                yield task_id, stored_terms(tree_id, canonical, xml, is_main)

    def _lexical_build(self) -> LexicalIndex:
        from taskkb.lexical import LexicalIndex

        with self.store.snapshot() as r:
            revision = r.revision()
            return LexicalIndex.build(self._lexical_docs(r), revision)

    def _lexical_catch_up(self, live: LexicalIndex) -> LexicalIndex:
        """Apply the store's changes since the index's revision; rebuild when that fails."""
        import numpy as np

        with self.store.snapshot() as r:
            revision = r.revision()
            changed = np.union1d(r.removed_since(live.revision), r.written_since(live.revision))
            fresh = list(self._lexical_docs(r, changed.tolist()))
            expected = r.count()
        updated = live.updated(fresh, remove=changed.tolist(), revision=revision)
        if len(updated) != expected:  # anything unexpected: the store is the truth
            return self._lexical_build()
        return updated

    def rebuild_lexical(self) -> LexicalIndex:
        """Throw the lexical index away and build it again from the database."""
        self._lexical = None
        path = self._lexical_path()
        if path is not None:
            path.unlink(missing_ok=True)
        return self.sync_lexical(save=True)

    def check_lexical(self) -> dict[str, Any]:
        """Compare the lexical index file with the database, changing nothing."""
        from taskkb.lexical import LexicalIndex

        path = self._lexical_path()
        out: dict[str, Any] = {"method": "lexical", "path": str(path),
                               "tasks_in_db": self.count(), "revision_db": self.store.revision(),
                               "tasks_in_index": None, "revision_index": None}
        if path is None or not path.exists():
            out["status"] = "missing"
            return out
        try:
            index = LexicalIndex.load(path)
        except ValueError as exc:
            out["status"] = f"unreadable ({exc})"
            return out
        out["tasks_in_index"] = len(index)
        out["revision_index"] = index.revision
        ok = index.revision == out["revision_db"] and len(index) == out["tasks_in_db"]
        out["status"] = "ok" if ok else "behind the database"
        return out

    # -- queries -----------------------------------------------------------------------

    def query_vector(
        self, query: Tree | int | str, method: str = "word"
    ) -> tuple[np.ndarray, int | None]:
        """The vector of a query and the stored task it is (to leave out of the answers).

        ``query`` is a tree, a stored task id, or free text (a phrase such as "pick up the
        cup and pour water": one action node's words for ``word``, a sentence for
        ``sentence``).
        """
        import numpy as np

        m = self.method(method)
        if isinstance(query, int):
            model = self.store.get_or_create_model(m.identity)
            ids, vectors = self.store.get_embeddings(method, model.id, [query])
            if len(ids) == 0:
                self.get(query)  # unknown id: the user's mistake
                raise TaskKBError(f"task {query} has no {method!r} embedding; ingest it with "
                                  f"--method {method}")
            return vectors[0], query
        if isinstance(query, Tree):
            resolved = self._resolve_for_query(query)
            vector = m.embed([resolved]).vectors[0]
            same = self.store.ids_by_content_hash([resolved.content_hash])
            return vector, same.get(resolved.content_hash)
        text = str(query).strip()
        if not text:
            raise TaskKBError("empty query text")
        return np.asarray(m.embed_text([text])[0], dtype=np.float32), None

    def _resolve_for_query(self, tree: Tree) -> Tree:
        from taskkb.formats import resolve_subtrees

        wanted = unresolved_ids(tree)
        if not wanted:
            return tree
        library = {}
        for ref in wanted:
            stored = self.store.tasks_by_tree_id(ref)
            if stored:
                library[ref] = stored[-1].tree()
        return resolve_subtrees([tree], library).trees[0] if library else tree

    def similar(
        self,
        query: Tree | int | str,
        k: int = 10,
        *,
        method: str = DEFAULT_SEARCH,
        measure: Measure = "angular",
        category: str | None = None,
        explain: bool = False,
        dense: str = DENSE_FOR_HYBRID,
    ) -> list[Result]:
        """The stored tasks most like ``query`` (a tree, a task id or text), best first.

        ``method`` is a dense method (``word``, ``typed``, ``sentence``: the paper's
        vectors), ``lexical`` (TF-IDF over every text field, :mod:`taskkb.lexical`) or
        ``hybrid`` (both, fused: :mod:`taskkb.hybrid`; ``dense`` names its dense method).
        ``measure="angular"`` ranks by Eq. (4). ``measure="magnitude"`` takes the
        ``RERANK_POOL * k`` best and re-ranks them by Eq. (5) of the dense vectors, ties
        broken by the first ranking: magnitude alone would match any tree of similar size,
        so it refines the neighbourhood rather than replacing it. The query task is never
        an answer. ``explain=True`` fills each result's ``explain``.
        """
        if method not in SEARCH_METHODS:
            raise TaskKBError(f"unknown method {method!r}: choose one of "
                              f"{', '.join(SEARCH_METHODS)}")
        if measure not in ("angular", "magnitude"):
            raise TaskKBError(f"unknown measure {measure!r}: angular or magnitude")
        if k < 1:
            raise TaskKBError("k must be at least 1")
        if isinstance(query, str):
            query = _checked_text(query)
        if method in ("lexical", "hybrid"):
            return self._similar_fused(query, k, method, measure, category, explain, dense)
        vector, own = self.query_vector(query, method)
        if isinstance(query, str) and not vector.any() and method != "sentence":
            raise TaskKBError("no word of the query is known to the word model; try "
                              "--method hybrid or other words")
        results = self.search_vector(vector, k, method=method, measure=measure,
                                     category=category, exclude=() if own is None else (own,))
        if explain:
            results = self._explained(results, query, method, dense=method, vector=vector)
        return results

    def _lexical_query(self, query: Tree | int | str) -> tuple[QueryVector, Tree | None]:
        """The lexical query vector, and the query tree when there is one."""
        from taskkb.fields import text_terms, tree_terms

        lexical = self.sync_lexical()
        if isinstance(query, int):
            self.get(query)  # an unknown id is the user's mistake
            return lexical.row_vector(query), self.get(query).tree()
        if isinstance(query, Tree):
            resolved = self._resolve_for_query(query)
            return lexical.query(tree_terms(resolved)), resolved
        return lexical.query(text_terms(query)), None

    def _similar_fused(self, query: Tree | int | str, k: int, method: str, measure: Measure,
                       category: str | None, explain: bool, dense: str) -> list[Result]:
        import numpy as np

        from taskkb import hybrid

        if dense not in ("word", "typed", "sentence"):
            raise TaskKBError(f"unknown dense method {dense!r}: word, typed or sentence")
        if self.count() == 0:
            raise TaskKBError("the knowledge base has no tasks yet: run 'taskkb ingest' first")
        if method == "lexical" and measure == "magnitude":
            raise TaskKBError("--measure magnitude needs a dense vector: use --method hybrid "
                              "or a dense method")
        q, _ = self._lexical_query(query)
        lexical = self.sync_lexical()
        own = query if isinstance(query, int) else None
        if isinstance(query, Tree):
            same = self.store.ids_by_content_hash([self._resolve_for_query(query).content_hash])
            own = next(iter(same.values()), None)
        exclude = () if own is None else (own,)
        allow = self._category_ids(category)
        pool = k * RERANK_POOL if measure == "magnitude" else k
        if method == "lexical":
            if q.empty:
                raise TaskKBError("no term of the query occurs in any stored task")
            ids, scores = lexical.search(q, pool, exclude=exclude, allow=allow)
            fused = [hybrid.Fused(int(i), float(sc), float(sc), 0.0)
                     for i, sc in zip(ids, scores, strict=True)]
            index, vector = None, None
        else:
            vector, _ = self.query_vector(query, dense)
            index = self.sync_index(dense)
            if q.empty and not np.asarray(vector).any():
                raise TaskKBError("nothing in the query is known: no term occurs in a stored "
                                  "task and no word has a vector")
            alpha = hybrid.ALPHA_TEXT if isinstance(query, str) else hybrid.ALPHA_TREE
            fused = hybrid.fuse(lexical, q, index, np.asarray(vector), pool, alpha,
                                exclude=exclude, allow=allow,
                                pool=max(hybrid.POOL, pool))
        return self._fused_results(fused, k, method, measure, index, vector, query, explain,
                                   dense)

    def _category_ids(self, category: str | None) -> np.ndarray | None:
        import numpy as np

        if category is None:
            return None
        allow = np.array([t.id for t in self.store.find_tasks(category=category)], np.int64)
        if len(allow) == 0:
            raise TaskKBError(f"no task has category {category!r}")
        return allow

    def _fused_results(self, fused: list, k: int, method: str, measure: Measure,
                       index: VectorIndex | None, vector: np.ndarray | None,
                       query: Tree | int | str, explain: bool, dense: str) -> list[Result]:
        import numpy as np

        from taskkb.similarity import angular_from_cosine

        ids = [f.task_id for f in fused]
        magnitude: dict[int, float | None] = dict.fromkeys(ids)
        if index is not None and vector is not None:
            qnorm = float(np.linalg.norm(vector))
            norms = index.norm_of(np.array(ids, dtype=np.int64))
            for tid, n in zip(ids, norms.tolist(), strict=True):
                biggest = max(n, qnorm)
                magnitude[tid] = 1 - abs(n - qnorm) / biggest if biggest > 0 else 1.0
        if measure == "magnitude":
            order = sorted(range(len(fused)), key=lambda i: (-(magnitude[ids[i]] or 0.0), i))
            fused = [fused[i] for i in order[:k]]
        fused = fused[:k]
        rows = {t.id: t for t in self.store.get_task_summaries([f.task_id for f in fused])}
        results = []
        for f in fused:
            task = rows.get(f.task_id)
            if task is None:
                continue  # removed by another process since the index was caught up
            cos = f.dense if method == "hybrid" else f.lexical
            score = magnitude[f.task_id] if measure == "magnitude" else f.score
            results.append(Result(len(results) + 1, task.id, task.tree_id, task.category,
                                  float(score), float(angular_from_cosine(np.array(cos))),
                                  magnitude[f.task_id], task.source))
        if explain:
            results = self._explained(results, query, method, dense=dense, vector=vector)
        return results

    def _explained(self, results: list[Result], query: Tree | int | str, method: str, *,
                   dense: str, vector: np.ndarray | None) -> list[Result]:
        """The results with ``explain`` filled in (see :func:`taskkb.hybrid.explanation`)."""
        import dataclasses

        import numpy as np

        from taskkb import hybrid
        from taskkb.fields import surface_forms, tree_surface_forms
        from taskkb.similarity import angular_from_cosine

        if not results:
            return results
        q, qtree = self._lexical_query(query)
        lexical = self.sync_lexical()
        ids = [r.id for r in results]
        lex_scores, lex_ranks = lexical.rank_of(q, ids)
        dense_part: dict[int, tuple[float, int]] = {}
        if vector is None and method != "lexical":
            vector, _ = self.query_vector(query, dense)
        if vector is not None and np.asarray(vector).any():
            index = self.sync_index(dense)
            everything = index.search(np.asarray(vector)[None, :], len(index))[0]
            position = {int(i): n + 1 for n, i in enumerate(everything.ids.tolist())}
            for i, c in zip(everything.ids.tolist(), everything.cosine.tolist(), strict=True):
                if i in ids:
                    dense_part[int(i)] = (float(c), position[int(i)])
        forms = (surface_forms(query) if isinstance(query, str)
                 else tree_surface_forms(qtree) if qtree is not None else {})
        q_actions = _leaf_ids(qtree) if qtree is not None else set()
        q_subtrees = subtree_ids(qtree) if qtree is not None else set()
        out = []
        for r, ls, lr in zip(results, lex_scores.tolist(), lex_ranks.tolist(), strict=True):
            tree = self.get(r.id).tree()
            signals: dict[str, dict[str, Any]] = {
                "lexical": {"score": round(ls, 6), "rank": int(lr)}}
            if r.id in dense_part:
                c, rank = dense_part[r.id]
                signals[dense] = {"score": round(float(angular_from_cosine(np.array(c))), 6),
                                  "cosine": round(c, 6), "rank": rank}
            if method == "hybrid":
                signals["hybrid"] = {"score": round(r.score, 6), "rank": r.rank}
            terms = [(forms.get(t, t), w) for t, w in lexical.shared_terms(q, r.id)]
            if isinstance(query, str):
                words = set(surface_forms(query))
                actions = sorted(i for i in _leaf_ids(tree)
                                 if set(surface_forms(i)) & words)
            else:
                actions = sorted(q_actions & _leaf_ids(tree))
            info = hybrid.explanation(signals=signals, shared_terms=terms,
                                      shared_actions=actions,
                                      shared_subtrees=sorted(q_subtrees & subtree_ids(tree)))
            out.append(dataclasses.replace(r, explain=info))
        return out

    def search_vector(
        self,
        vector: np.ndarray,
        k: int = 10,
        *,
        method: str = "word",
        measure: Measure = "angular",
        category: str | None = None,
        exclude: Iterable[int] = (),
    ) -> list[Result]:
        """The stored tasks nearest a vector (see :meth:`similar`)."""
        import numpy as np

        if k < 1:
            raise TaskKBError("k must be at least 1")
        if measure not in ("angular", "magnitude"):
            raise TaskKBError(f"unknown measure {measure!r}: angular or magnitude")
        index = self.sync_index(method)
        if len(index) == 0:
            if self.count() == 0:
                raise TaskKBError("the knowledge base has no tasks yet: run 'taskkb ingest' "
                                  "first")
            raise TaskKBError(f"no stored task has a {method!r} vector yet: run 'taskkb "
                              f"ingest --method {method} ...' on its files")
        allow = None
        if category is not None:
            allow = np.array([t.id for t in self.store.find_tasks(category=category)], np.int64)
            if len(allow) == 0:
                raise TaskKBError(f"no task has category {category!r}")
        ranked = rank_hits(index, np.asarray(vector), k, measure, exclude=exclude, allow=allow)
        tasks = {t.id: t for t in self.store.get_task_summaries([r[0] for r in ranked])}
        results = []
        for rank, (task_id, score, angular, magnitude) in enumerate(ranked, start=1):
            task = tasks.get(task_id)
            if task is None:
                continue  # removed by another process since the index was caught up
            results.append(Result(rank, task.id, task.tree_id, task.category, score, angular,
                                  magnitude, task.source))
        return results


def rank_hits(
    index: VectorIndex,
    vector: np.ndarray,
    k: int,
    measure: Measure,
    *,
    exclude: Iterable[int] = (),
    allow: np.ndarray | None = None,
) -> list[tuple[int, float, float, float]]:
    """``(task id, score, angular, magnitude)`` of the best ``k`` by a measure (see
    :meth:`KnowledgeBase.similar` for how magnitude re-ranks the angular neighbours)."""
    import numpy as np

    from taskkb.similarity import angular_from_cosine

    pool = k * RERANK_POOL if measure == "magnitude" else k
    hits = index.search(vector[None, :], pool, exclude=exclude, allow=allow)[0]
    qnorm = float(np.linalg.norm(vector))
    norms = index.norm_of(hits.ids)
    biggest = np.maximum(norms, qnorm)
    with np.errstate(divide="ignore", invalid="ignore"):
        magnitude = np.where(biggest > 0, 1 - np.abs(norms - qnorm) / biggest, 1.0)
    angular = angular_from_cosine(hits.cosine)
    order = np.arange(len(hits.ids))
    if measure == "magnitude":
        order = np.lexsort((-angular, -magnitude))[:k]
    return [
        (int(hits.ids[i]),
         float(magnitude[i] if measure == "magnitude" else angular[i]),
         float(angular[i]), float(magnitude[i]))
        for i in order
    ]


def _leaf_ids(tree: Tree) -> set[str]:
    """The IDs of a tree's actions and conditions."""
    return {n.id for _, n in tree.walk() if n.kind.is_leaf_kind}


def _checked_text(text: str) -> str:
    """A free-text query, or the user's mistake in one line."""
    from taskkb.fields import MAX_QUERY_CHARS
    from taskkb.text import query_words, split_identifier

    text = text.strip()
    if not text:
        raise TaskKBError("empty query text")
    if len(text) > MAX_QUERY_CHARS:
        raise TaskKBError(f"query text of {len(text):,} characters: at most "
                          f"{MAX_QUERY_CHARS:,}")
    if not split_identifier(text):
        raise TaskKBError("the query text has no words (only punctuation)")
    if not query_words(text):
        raise TaskKBError("the query text has only stop words ('the', 'and', ...)")
    return text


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
