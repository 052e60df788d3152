"""The knowledge base's derived indexes: FAISS per method, the lexical index; each
caught up with the store by revision."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError
from taskkb.kb.lexical_counts import LEXICAL_CHUNK, Counts

if TYPE_CHECKING:
    import numpy as np

    from taskkb.index import VectorIndex
    from taskkb.lexical import LexicalIndex


@dataclass
class _LiveIndex:
    """An index held in memory with the store revision it reflects."""

    index: VectorIndex
    revision: int
    model_id: int
    path: Path | None


class IndexesMixin:
    """The FAISS and lexical indexes of a :class:`~taskkb.kb.KnowledgeBase`."""

    # -- indexes -----------------------------------------------------------------------

    def _index_base(self) -> Path | None:
        """The directory of this knowledge base's derived index files (None: an in-memory
        database, whose indexes stay in memory)."""
        from taskkb.location import index_dir_of

        if self._index_dir is not None:
            return self._index_dir
        from sqlalchemy.engine import make_url

        url = make_url(self.store.url)
        if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
            return index_dir_of(Path(url.database))
        if url.get_backend_name() == "sqlite":
            return None
        from taskkb.location import server_index_dir

        return server_index_dir(self.store.url)

    def _index_path(self, name: str, model_name: str, checksum: str) -> Path | None:
        from taskkb.location import index_file

        base = self._index_base()
        return None if base is None else index_file(base, name, model_name, checksum,
                                                     self.index_kind)

    def sync_index(self, name: str = "word", *, save: bool = False) -> VectorIndex:
        """The index of a method, caught up with the store (any process's writes)."""
        from taskkb.index import Manifest, VectorIndex

        method = self.method(name)
        identity = method.identity
        live = self._indexes.get(name)
        revision = self.store.revision()
        if live is not None and live.revision == revision:
            return live.index
        model = self.store.find_model(identity)
        if model is None:
            # No vector of this model is stored: nothing to index (and a query writes
            # nothing: the model's row is made by the first ingest that embeds with it).
            self._indexes.pop(name, None)
            return VectorIndex(identity.dim, kind=self.index_kind)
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

        with self.store.snapshot() as r:
            revision = r.revision()
            index = VectorIndex.from_chunks(dim, self.index_kind,
                                            r.iter_embeddings(name, model_id))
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

    def _lexical_path(self, profile: str = "tree") -> Path | None:
        from taskkb.location import lexical_file
        from taskkb.versions import FIELDS_VERSION

        base = self._index_base()
        return None if base is None else lexical_file(base, profile, FIELDS_VERSION)

    def sync_lexical(self, profile: str = "tree", *, save: bool = False) -> LexicalIndex:
        """The lexical index of a profile (``tree`` for tree queries, ``text`` for text
        queries; :data:`taskkb.fields.PROFILES`), caught up with the store (any process's
        writes). The profiles are kept in step: catching one up catches up all of them,
        reading each changed task once."""
        from taskkb.fields import PROFILES

        if profile not in PROFILES:
            raise TaskKBError(f"unknown lexical profile {profile!r}: "
                              f"{', '.join(PROFILES)}")
        live = self._lexical.get(profile)
        if live is not None and not save and live.revision == self.store.revision():
            return live
        self._sync_lexicals(save=save)
        return self._lexical[profile]

    def sync_lexical_if_built(self) -> None:
        """Catch the lexical indexes up when they exist (in memory or on disk), as an
        ingest does at its end: the writer pays for the merge, not the next query. An
        index never built is left to the first query that needs one (building it is a
        pass over every task, which an ingest should not cost)."""
        from taskkb.fields import PROFILES

        paths = [self._lexical_path(p) for p in PROFILES]
        if self._lexical or any(p is not None and p.exists() for p in paths):
            self._sync_lexicals(save=False)

    def _sync_lexicals(self, *, save: bool = False, rebuild: bool = False) -> None:
        import numpy as np

        from taskkb.fields import PROFILES
        from taskkb.lexical import LexicalIndex, saved_revision, stack_counts

        paths = {p: self._lexical_path(p) for p in PROFILES}
        current: dict[str, LexicalIndex | None] = {}
        for profile, path in paths.items():
            live = None if rebuild else self._lexical.get(profile)
            if live is not None and path is not None and \
                    (saved_revision(path) or -1) > live.revision:
                # Another process (another server, an ingest) saved the index further on
                # than this one holds it: its files are read (milliseconds: a small delta
                # beside a mapped main file) rather than the same catch-up made again; what
                # came after them is caught up below.
                try:
                    saved = LexicalIndex.load(path)
                    if saved.revision > live.revision:
                        live = saved
                except ValueError:
                    pass  # unreadable: the one in memory is caught up instead
            if live is None and not rebuild and path is not None and path.exists():
                try:
                    live = LexicalIndex.load(path)
                except ValueError:
                    live = None  # unreadable or truncated: rebuilt below
            current[profile] = live
        changed: set[str] = set()
        with self.store.snapshot() as r:
            revision = r.revision()
            expected = r.count()
            build = [p for p, live in current.items() if live is None]
            if build:
                ids, parts = self._lexical_counts(r, build, expected=expected)
                for p in build:  # a profile at a time: its parts freed as it is built
                    current[p] = LexicalIndex.empty(revision).updated_counts(
                        ids, *stack_counts(parts.pop(p)), revision=revision)
                changed.update(build)
            behind: dict[int, list[str]] = {}
            for p, live in current.items():
                if live is not None and live.revision != revision:
                    behind.setdefault(live.revision, []).append(p)
            for since, profiles in behind.items():
                gone = np.union1d(r.removed_since(since), r.written_since(since)).tolist()
                ids, parts = self._lexical_counts(r, profiles, gone, expected=len(gone))
                for p in profiles:
                    live = current[p]
                    assert live is not None
                    current[p] = live.updated_counts(ids, *stack_counts(parts.pop(p)),
                                                     remove=gone, revision=revision)
                changed.update(profiles)
        wrong = any(live is None or len(live) != expected for live in current.values())
        if wrong and not rebuild:  # anything unexpected: the store is the truth
            self._sync_lexicals(save=save, rebuild=True)
            return
        for p, live in current.items():
            assert live is not None
            self._lexical[p] = live
            path = paths[p]
            if (save or p in changed) and path is not None:
                with contextlib.suppress(OSError):  # a read-only location: kept in memory
                    # Where each row's postings are: for queries by a stored task's id,
                    # which search the tree profile only.
                    live.save(path, by_row=p == "tree")

    def _lexical_counts(self, r: Any, profiles: Sequence[str],
                        task_ids: Sequence[int] | None = None, *, expected: int = 0
                        ) -> tuple[np.ndarray, dict[str, list[Counts]]]:
        """The task ids (all, or ``task_ids`` still stored) and each profile's count
        matrices, one per chunk of ``LEXICAL_CHUNK`` tasks (:mod:`taskkb.kb.lexical_counts`:
        each distinct piece analysed once per chunk, in worker processes for a large
        build, so that memory is bounded by a chunk's pieces and the postings, however
        large the knowledge base). ``expected`` is about how many tasks there are."""
        import numpy as np

        from taskkb.kb.lexical_counts import counted_chunks

        ids: list[int] = []
        parts: dict[str, list[Counts]] = {p: [] for p in profiles}
        pages = r.text_rows(task_ids, batch=min(2_000, LEXICAL_CHUNK))
        for chunk_ids, counts in counted_chunks(pages, profiles, expected_rows=expected,
                                                size=LEXICAL_CHUNK):
            ids.extend(chunk_ids)
            for p in profiles:
                parts[p].append(counts[p])
        return np.array(ids, dtype=np.int64), parts

    def rebuild_lexical(self) -> LexicalIndex:
        """Throw the lexical indexes (every profile) away and build them again from the
        database; returns the tree profile's."""
        from taskkb.fields import PROFILES
        from taskkb.lexical import delta_path

        for path in (self._lexical_path(p) for p in PROFILES):
            if path is not None:
                path.unlink(missing_ok=True)
                delta_path(path).unlink(missing_ok=True)
        self._lexical.clear()
        self._sync_lexicals(save=True, rebuild=True)
        return self._lexical["tree"]

    def check_lexical(self) -> dict[str, Any]:
        """Compare the lexical index files with the database, changing nothing; ``status``
        is "ok" when every profile's is (each is under ``profiles``)."""
        from taskkb.fields import PROFILES
        from taskkb.lexical import LexicalIndex

        count, revision = self.count(), self.store.revision()
        profiles: dict[str, dict[str, Any]] = {}
        for profile in PROFILES:
            path = self._lexical_path(profile)
            one: dict[str, Any] = {"path": str(path), "tasks_in_index": None,
                                   "revision_index": None}
            profiles[profile] = one
            if path is None or not path.exists():
                one["status"] = "missing"
                continue
            try:
                index = LexicalIndex.load(path)
            except ValueError as exc:
                one["status"] = f"unreadable ({exc})"
                continue
            one["tasks_in_index"] = len(index)
            one["revision_index"] = index.revision
            ok = index.revision == revision and len(index) == count
            one["status"] = "ok" if ok else "behind the database"
        worst = next((p for p in profiles.values() if p["status"] != "ok"), profiles["tree"])
        return {"method": "lexical", "path": worst["path"], "tasks_in_db": count,
                "revision_db": revision, "tasks_in_index": worst["tasks_in_index"],
                "revision_index": worst["revision_index"], "status": worst["status"],
                "profiles": profiles}
