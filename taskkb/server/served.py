"""One :class:`~taskkb.kb.KnowledgeBase` shared by every request thread.

The threading model. Most endpoints are plain (sync) functions, run by Starlette in its
thread pool, so their numpy, FAISS and database work runs beside the event loop and beside
the other requests (FAISS and numpy release the GIL while they compute). The hot one,
``similar`` by id or text, runs on the event loop itself when it is small
(``app.runs_inline``), its indexes are current, its model is loaded and the index lock is
free (:meth:`ServedKB.read_if_current`): a few milliseconds of CPU that would hold the GIL
in a worker thread as well, without the thread switches; a catch-up, a tree to parse or a
costly query still goes to the thread pool. With ``--workers N`` each process has its
own event loop, so N such queries run at once. One knowledge base object serves them all:
its SQLAlchemy engine is thread-safe (a connection per request from its pool) and its
indexes are held in memory once.

What is not thread-safe is catching an index up: a FAISS index is changed in place. So:

* every request first reads the store's revision (one small query); when it equals the
  revision the pinned indexes reflect, it runs at once under the *shared* side of a
  readers-writer lock, and the knowledge base's own ``sync_index``/``sync_lexical`` calls
  return the pinned indexes without looking at the store again;
* when the revision moved (this process or another one wrote), the first request that sees
  it catches up (one at a time): the lexical indexes first, built as new objects while
  other requests go on with the old ones, then the FAISS indexes in place under the
  *exclusive* side of the lock (milliseconds for a small change), and the pins move. A
  request that waited for that catch-up goes on as soon as the pins reach the revision it
  saw (what committed before it began), without waiting for writes that came later;
* writes (ingest, remove) are serialised by a mutex of their own (the store serialises
  writers across processes anyway) and run without the index lock: their own index
  catch-up is turned off, and the writer catches the indexes up once, as above, before
  it answers, so that its write is in the next answer of this server; another server sees
  it on its next request.

A query between another process's commit and this server's catch-up can name a task removed
since: the knowledge base leaves such answers out (as it does for the CLI).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from taskkb.kb import KnowledgeBase

if TYPE_CHECKING:
    from taskkb.index import VectorIndex
    from taskkb.lexical import LexicalIndex

_T = TypeVar("_T")
DENSE = ("word", "sentence", "typed")


class RWLock:
    """Many readers or one writer; a waiting writer stops new readers (no starvation)."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._readers = 0
        self._writer = False
        self._waiting = 0

    @contextmanager
    def shared(self) -> Iterator[None]:
        """Hold the lock beside other readers."""
        with self._cond:
            while self._writer or self._waiting:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                if self._readers == 0:
                    self._cond.notify_all()

    @contextmanager
    def try_shared(self) -> Iterator[bool]:
        """:meth:`shared` if it can be had at once (no writer holding it or waiting for
        it): yields True, held; else yields False at once, not held (for the event loop,
        which must not wait behind a writer that waits for slow readers)."""
        with self._cond:
            got = not (self._writer or self._waiting)
            if got:
                self._readers += 1
        try:
            yield got
        finally:
            if got:
                with self._cond:
                    self._readers -= 1
                    if self._readers == 0:
                        self._cond.notify_all()

    @contextmanager
    def exclusive(self) -> Iterator[None]:
        """Hold the lock alone."""
        with self._cond:
            self._waiting += 1
            while self._writer or self._readers:
                self._cond.wait()
            self._waiting -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._cond.notify_all()


class _PinnedKB(KnowledgeBase):
    """A knowledge base whose index catch-up only happens when :class:`ServedKB` says so.

    In a request thread (``frozen``), ``sync_index``/``sync_lexical`` return the indexes
    pinned at the last catch-up instead of catching up themselves."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._local = threading.local()
        self._loading = threading.Lock()
        self.pinned_dense: dict[str, VectorIndex] = {}
        self.pinned_lexical: dict[str, LexicalIndex] = {}

    def method(self, name: str):  # type: ignore[no-untyped-def]
        """The embedding method of this name, loaded once even when threads ask at once."""
        if name not in self._methods:
            with self._loading:
                return super().method(name)
        return self._methods[name]

    def loaded(self, names: Iterable[str]) -> bool:
        """Whether the embedding methods of these names are loaded already."""
        return all(name in self._methods for name in names)

    @property
    def frozen(self) -> bool:
        return getattr(self._local, "frozen", False)

    @contextmanager
    def freeze(self) -> Iterator[None]:
        """Index catch-up off in this thread for the block."""
        before = self.frozen
        self._local.frozen = True
        try:
            yield
        finally:
            self._local.frozen = before

    def sync_index(self, name: str = "word", *, save: bool = False) -> VectorIndex:
        if self.frozen:
            pinned = self.pinned_dense.get(name)
            if pinned is None:
                raise RuntimeError(f"the {name!r} index was not caught up for this request")
            return pinned
        return super().sync_index(name, save=save)

    def sync_lexical(self, profile: str = "tree", *, save: bool = False) -> LexicalIndex:
        if self.frozen:
            pinned = self.pinned_lexical.get(profile)
            if pinned is None:
                raise RuntimeError("the lexical index was not caught up for this request")
            return pinned
        return super().sync_lexical(profile, save=save)

    def sync_lexical_if_built(self) -> None:
        if not self.frozen:
            super().sync_lexical_if_built()


class ServedKB:
    """The knowledge base of a server, with the locks of the threading model above."""

    def __init__(self, db: str | None, *, index_kind: str = "flat",
                 index_dir: str | None = None) -> None:
        self.kb = _PinnedKB(db, index_kind=index_kind, index_dir=index_dir)  # type: ignore[arg-type]
        self._gate = RWLock()
        self._catching = threading.Lock()
        self._writing = threading.Lock()
        self.revision = -1  # the store revision the pinned indexes reflect
        self._lexical_wanted = False

    def close(self) -> None:
        """Release the database connections."""
        self.kb.close()

    def warm_up(self, methods: Iterable[str] = ("word",), lexical: bool = True) -> None:
        """Load the models and indexes a first query needs, before serving."""
        if self.kb.count() == 0:
            lexical = False
        for name in methods:  # the model itself (a word method loads its vectors lazily)
            self.kb.method(name).embed_text(["warm up"])
        self.catch_up(methods, lexical)
        if lexical:  # SciPy's kernel, imported and checked (0.1-0.2 s) before the first query
            from taskkb.lexical.kernel import column_adder

            column_adder()

    def index_revisions(self) -> dict[str, int]:
        """The store revision each pinned index reflects (``lexical``: its tree profile)."""
        out = {name: self.revision for name in self.kb.pinned_dense}
        lex = self.kb.pinned_lexical.get("tree")
        if lex is not None:
            out["lexical"] = int(lex.revision)
        return out

    def catch_up(self, dense: Iterable[str] = (), lexical: bool = False) -> None:
        """Bring the pinned indexes (and those named) up to the store's revision."""
        wanted = set(dense) | set(self.kb.pinned_dense)
        lexical = lexical or self._lexical_wanted
        seen = self.kb.store.revision()
        if self._current(seen, wanted, lexical):
            return
        with self._catching:  # one at a time
            # Whoever caught up while this request waited may have covered what it saw:
            # then it need not wait for later writes too (they began after it did).
            if self._current(seen, wanted, lexical):
                return
            revision = self.kb.store.revision()
            fresh_lexical: dict[str, LexicalIndex] = {}
            if lexical:
                from taskkb.fields import PROFILES

                # New objects: requests under the shared lock keep using the old ones.
                fresh_lexical = {p: self.kb.sync_lexical(p) for p in PROFILES}
                self._lexical_wanted = True
            with self._gate.exclusive():
                for name in sorted(wanted):
                    self.kb.pinned_dense[name] = self.kb.sync_index(name)
                self.kb.pinned_lexical.update(fresh_lexical)
                self.revision = revision

    def _current(self, revision: int, wanted: set[str], lexical: bool) -> bool:
        return (self.revision >= revision and wanted <= set(self.kb.pinned_dense)
                and (not lexical or bool(self.kb.pinned_lexical)))

    def read_if_current(self, fn: Callable[[KnowledgeBase], _T], *,
                        dense: Iterable[str] = (), lexical: bool = False
                        ) -> tuple[bool, _T | None]:
        """``(True, fn(kb))`` when the pinned indexes already reflect the store's revision
        (one small query) and the index lock can be had at once, else ``(False, None)``
        without calling ``fn``: then :meth:`read` (in a worker thread) catches up or
        waits. For the event loop's thread: it never waits for the lock (a catch-up
        waiting for it waits for every slow read in the thread pool)."""
        dense = set(dense)
        if not self.kb.loaded(dense):  # a model's first load takes seconds: not here
            return False, None
        wanted = dense | set(self.kb.pinned_dense)
        # One read transaction for the check and the query's reads (Store.pinned).
        with self.kb.store.pinned():
            if not self._current(self.kb.store.revision(), wanted,
                                 lexical or self._lexical_wanted):
                return False, None
            with self._gate.try_shared() as got:
                if not got:
                    return False, None
                with self.kb.freeze():
                    return True, fn(self.kb)

    def read(self, fn: Callable[[KnowledgeBase], _T], *, dense: Iterable[str] = (),
             lexical: bool = False) -> _T:
        """``fn(kb)`` for a query, its indexes caught up first (see the module doc)."""
        self.catch_up(dense, lexical)
        with self._gate.shared(), self.kb.freeze():
            return fn(self.kb)

    def plain(self, fn: Callable[[KnowledgeBase], _T]) -> _T:
        """``fn(kb)`` for a read that uses no index (database reads only)."""
        with self.kb.freeze():
            return fn(self.kb)

    def write(self, fn: Callable[[KnowledgeBase], _T]) -> _T:
        """``fn(kb)`` for a write, one at a time; the indexes caught up after it."""
        with self._writing:
            with self.kb.freeze():
                out = fn(self.kb)
            self.catch_up()
        return out


def needs(method: str, dense: str = "word", *, explain: bool = False
          ) -> tuple[set[str], bool]:
    """The dense indexes and whether the lexical ones a ``similar`` query uses (an
    explanation reads the lexical index whatever the method)."""
    if method == "hybrid":
        return {dense}, True
    if method == "lexical":  # no dense vector, even to explain
        return set(), True
    if method in DENSE:
        return {method}, explain
    return set(), False
