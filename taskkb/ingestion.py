"""Preparing input files for the store, in worker processes when there are many.

Preparing is everything an ingest needs from a file that does not depend on what the
knowledge base holds: reading and parsing the file, and its text hashed and compressed as the
store keeps it; and for each of its trees, the canonical JSON (and compressed), the SHA-256 of
that JSON, the sub-tree IDs the tree uses, and its vector under each method. This is the
CPU-heavy part of an ingest. The main process keeps only what needs the
database: deduplication, linking sub-trees across files, the writes.

With ``jobs`` workers, chunks of files are prepared in forked worker processes while the
main process writes the batches already prepared (and prepares chunks itself whenever it
would otherwise wait). Only strings, bytes and small dicts come back
from a worker, because pickling :class:`~taskkb.tree.Node` trees costs more than parsing the
XML again. The main process rebuilds a tree from its canonical JSON only when it needs one:
to link a sub-tree reference that the knowledge base can resolve, or to re-link the stored
tasks that use a tree just (re)defined.

Workers are used on Linux only (fork: they inherit the loaded word vectors; no re-import of
the caller's script), for methods that declare ``parallel = True`` (numpy and scipy only:
``word`` and ``typed``; the sentence encoder's TensorFlow is not fork-safe), and never for
standard input.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError
from taskkb.formats import DEFAULT_LIMITS, format_of, read_text
from taskkb.formats.btcpp import read_btcpp
from taskkb.formats.safexml import read_bounded
from taskkb.store.packing import PackedText, pack_utf8
from taskkb.tree import Kind, Tree

if TYPE_CHECKING:
    from taskkb.encoders.identity import ModelIdentity
    from taskkb.methods import EmbeddingMethod
    from taskkb.sources import Source

DEFAULT_CHUNK = 250  # files per unit of work sent to a worker
MIN_FILES_PER_WORKER = 1000  # fewer files than this per worker: not worth forking
WORKER_NICENESS = 5  # workers run at a lower priority than the process that writes


def ref_map(tree: Tree) -> dict[str, bool]:
    """Every ``SubTree`` ID the tree uses, with whether every use of it is linked (one walk)."""
    refs: dict[str, bool] = {}
    for _, n in tree.walk():
        if n.kind is Kind.SUBTREE:
            refs[n.id] = refs.get(n.id, True) and bool(n.children)
    return refs


@dataclass(slots=True)
class PreparedTree:
    """One tree, ready for the store.

    ``refs`` maps each ``SubTree`` ID the tree uses to whether every use is linked;
    ``vectors`` maps a method's name to the tree's float32 vector as bytes; ``packed_json``
    is the canonical JSON as the store keeps it (compressed). ``tree`` is kept when prepared
    in this process, and rebuilt from ``canonical_json`` on demand otherwise.
    """

    tree_id: str
    canonical_json: str
    content_hash: str
    refs: dict[str, bool]
    vectors: dict[str, bytes]
    packed_json: bytes
    tree: Tree | None = None

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # Plain fields to and from a worker (the default for a slots class is slower).
        return PreparedTree, (self.tree_id, self.canonical_json, self.content_hash, self.refs,
                              self.vectors, self.packed_json, self.tree)

    @property
    def unresolved(self) -> set[str]:
        """IDs of the ``SubTree`` leaves no definition was linked to."""
        return {ref for ref, linked in self.refs.items() if not linked}

    def get_tree(self) -> Tree:
        """The tree itself (rebuilt from its canonical JSON the first time, if need be)."""
        if self.tree is None:
            self.tree = Tree.from_dict(json.loads(self.canonical_json))
        return self.tree


@dataclass(slots=True)
class PreparedFile:
    """One input file as prepared: its trees, or why it was rejected. ``packed`` is its
    text hashed and compressed for the store, once it has trees to store."""

    name: str
    has_path: bool
    trees: list[PreparedTree] = field(default_factory=list)
    main_tree_id: str | None = None
    format: str = ""
    text: str | None = None
    error: str | None = None
    packed: PackedText | None = None

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return PreparedFile, (self.name, self.has_path, self.trees, self.main_tree_id,
                              self.format, self.text, self.error, self.packed)


@dataclass(slots=True)
class PreparedChunk:
    """Prepared files, in input order, with the identity of each method's model."""

    files: list[PreparedFile]
    models: dict[str, ModelIdentity]


def read_source(source: Source) -> tuple[PreparedFile, list[tuple[Tree, bool]]]:
    """Read and parse one input; never raises for bad input (it is reported instead).

    Each tree comes with whether it may hold ``SubTree`` nodes (else its references need
    no walk)."""
    has_path = source.path is not None
    try:
        source.name.encode("utf-8")
    except UnicodeEncodeError:  # a byte name from the file system that is not UTF-8
        shown = source.name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
        return PreparedFile(shown, has_path, error=f"{shown}: the file name is not valid "
                            "UTF-8 (it could not be stored or shown): rename the file"), []
    try:
        if source.path is None:
            from taskkb.sources import read_stdin

            data = read_stdin(DEFAULT_LIMITS.max_bytes)
            doc = read_text(data, source=source.name)
        else:
            data = read_bounded(source.path, DEFAULT_LIMITS)
            base_dir = os.path.dirname(source.path) or "."
            fmt = format_of(source.name)
            if fmt == "xml":  # what read_text does with it, one call less
                doc = read_btcpp(data, source.name, base_dir=base_dir, limits=DEFAULT_LIMITS)
            else:
                doc = read_text(data, source=source.name, fmt=fmt, base_dir=base_dir)
    except TaskKBError as exc:
        return PreparedFile(source.name, has_path, error=str(exc)), []
    except OSError as exc:
        return PreparedFile(source.name, has_path, error=exc.strerror or str(exc)), []
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = None  # a declared non-UTF-8 encoding: the canonical JSON is kept anyway
    got = PreparedFile(source.name, has_path, [], doc.main_tree_id, doc.format, text)
    return got, [(tree, doc.has_subtrees) for tree in doc.trees]


def prepare_trees(
    trees: Sequence[Tree], methods: Mapping[str, EmbeddingMethod], *, keep_trees: bool = True,
    may_refer: Sequence[bool] | None = None,
) -> tuple[list[PreparedTree], dict[str, ModelIdentity]]:
    """Canonical JSON, hash, references and every method's vector, for a batch of trees.

    ``may_refer[i]`` False says tree ``i`` has no ``SubTree`` node (default: look)."""
    vectors: dict[str, list[bytes]] = {}
    models: dict[str, ModelIdentity] = {}
    for name, method in methods.items():
        batch = method.embed(trees) if trees else None
        if batch is not None:
            rows = batch.vectors.astype("<f4", copy=False)
            vectors[name] = [row.tobytes() for row in rows]
            models[name] = batch.model
    out: list[PreparedTree] = []
    sha256 = hashlib.sha256
    for i, tree in enumerate(trees):
        canonical = tree.canonical_json()
        raw = canonical.encode("utf-8")
        out.append(PreparedTree(
            tree.id,
            canonical,
            sha256(raw).hexdigest(),
            ref_map(tree) if may_refer is None or may_refer[i] else {},
            {name: rows[i] for name, rows in vectors.items()},
            pack_utf8(raw),
            tree if keep_trees else None,
        ))
    return out, models


def prepare_sources(
    sources: Sequence[Source], methods: Mapping[str, EmbeddingMethod], *,
    keep_trees: bool = True,
) -> PreparedChunk:
    """Read and prepare a chunk of inputs (all their trees embedded as one batch)."""
    files: list[PreparedFile] = []
    trees: list[Tree] = []
    may_refer: list[bool] = []
    counts: list[int] = []
    for source in sources:
        got, file_trees = read_source(source)
        files.append(got)
        for tree, refers in file_trees:
            trees.append(tree)
            may_refer.append(refers)
        counts.append(len(file_trees))
    prepared, models = prepare_trees(trees, methods, keep_trees=keep_trees,
                                     may_refer=may_refer)
    start = 0
    for got, n in zip(files, counts, strict=True):
        got.trees = prepared[start : start + n]
        start += n
        if n and got.text is not None:
            got.packed = PackedText.of(got.text)
    return PreparedChunk(files, models)


# --------------------------------------------------------------------------------------
# Worker processes

_WORKER_METHODS: dict[str, Any] = {}  # a worker's methods, set by its initializer


def _init_worker(parent: int, methods: Mapping[str, EmbeddingMethod]) -> None:
    """Worker initializer (``methods`` arrive through fork, not pickling): the worker dies
    with the ingest, leaves Ctrl-C to it and yields the CPU to its writes
    (:func:`taskkb.workers.tie_to_parent`)."""
    from taskkb.workers import tie_to_parent

    _WORKER_METHODS.clear()
    _WORKER_METHODS.update(methods)
    tie_to_parent(parent, WORKER_NICENESS)


def _prepare_in_worker(sources: list[Source]) -> PreparedChunk:
    return prepare_sources(sources, _WORKER_METHODS, keep_trees=False)


def worker_count(jobs: int | None, n_files: int, methods: Mapping[str, EmbeddingMethod],
                 sources: Sequence[Source]) -> int:
    """How many worker processes to use beside this one (0: none).

    ``jobs`` is that number; ``None`` is one per usable CPU, with at least
    :data:`MIN_FILES_PER_WORKER` files for each (forking costs more than it saves on a small
    ingest). This process prepares files too, whenever it would otherwise wait for a
    worker; on 2 CPUs, 2 workers and this process measured fastest (6,450 trees/s against
    6,120 with one worker; docs/performance.md). Workers need Linux (fork), methods with
    ``parallel = True`` and no standard input; else there are none.
    """
    if not sys.platform.startswith("linux"):
        return 0
    if not all(getattr(m, "parallel", False) for m in methods.values()):
        return 0
    if any(s.path is None for s in sources):
        return 0
    if jobs is None:
        from taskkb.workers import usable_cpus

        return min(usable_cpus(), n_files // MIN_FILES_PER_WORKER)
    return max(0, jobs)


def prepared_chunks(
    sources: Iterable[Source],
    methods: Mapping[str, EmbeddingMethod],
    *,
    jobs: int | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    ahead: int = 0,
    work: int = 0,
) -> Iterator[PreparedChunk]:
    """The inputs, prepared, chunk by chunk in input order.

    ``sources`` is read as it goes (an iterator is fine: nothing here grows with the number
    of files). With workers, ``ahead`` files (a batch: what the consumer takes before it
    writes) and two chunks per worker are in flight ahead of the consumer, so the workers go
    on while it writes and memory stays bounded whatever the number of files. When the
    chunk asked for is not ready, this process prepares the next chunk not yet handed out
    rather than wait: it has a CPU of its own, and one process per CPU, no more, is what
    runs fastest. A chunk with standard input in it is always prepared here. ``work`` is
    the input's size in typical one-tree files (a file of 100 trees counts for about 100),
    when it is larger than the number of files a sequence has: it decides, with ``jobs``,
    whether workers are worth starting.
    """
    probe = sources if isinstance(sources, Sequence) else ()
    workers = worker_count(jobs, max(len(probe), work), methods, probe)
    if workers == 0:
        # In this process alone, a chunk is a whole batch, as the embedding batch always was
        # (the sentence encoder's last bits depend on what else is in its batch).
        for chunk in _chunked(sources, max(chunk_size, ahead)):
            yield prepare_sources(chunk, methods)
        return
    if probe:
        workers = min(workers, -(-len(probe) // chunk_size))

    import multiprocessing
    from concurrent.futures import Future, ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    for method in methods.values():  # load models once, before forking
        method.embed([])
    # In flight: one batch and two chunks per worker; chunks prepared here count too.
    window = -(-ahead // chunk_size) + 2 * workers
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                               initializer=_init_worker,
                               initargs=(os.getpid(), dict(methods)))
    chunks = _chunked(sources, chunk_size)

    def hand_out(prepare_here: bool) -> bool:
        """The next chunk to a worker (or prepared here); False when there is none."""
        nonlocal handed
        chunk = next(chunks, None)
        if chunk is None:
            return False
        if prepare_here or any(s.path is None for s in chunk):
            slots[handed] = prepare_sources(chunk, methods)
        else:
            slots[handed] = pool.submit(_prepare_in_worker, chunk)
        handed += 1
        return True

    try:
        slots: dict[int, Future[PreparedChunk] | PreparedChunk] = {}
        handed = 0  # chunks handed out so far (to a worker, or prepared here)
        i = 0
        while True:
            while len(slots) < window and hand_out(False):
                pass
            if i not in slots:
                return  # every chunk was handed out and given back
            item = slots.pop(i)
            if isinstance(item, Future):
                while not item.done() and len(slots) < window and hand_out(True):
                    pass
                item = item.result()
            yield item
            i += 1
    except BrokenProcessPool:
        raise TaskKBError(
            "an ingest worker process died (killed, or out of memory); every batch "
            "committed so far is kept: run the same command again, or with --jobs 0"
        ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _chunked(items: Iterable[Source], size: int) -> Iterator[list[Source]]:
    """Consecutive lists of ``size`` items (the last may be shorter), read as they go."""
    it = iter(items)
    while chunk := list(itertools.islice(it, size)):
        yield chunk


__all__ = [
    "PreparedChunk",
    "PreparedFile",
    "PreparedTree",
    "prepare_sources",
    "prepare_trees",
    "prepared_chunks",
    "read_source",
    "ref_map",
    "worker_count",
]
