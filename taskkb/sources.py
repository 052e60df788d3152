"""Where ingested trees come from: files, directories (recursive), globs and standard input."""

from __future__ import annotations

import glob
import os
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from taskkb.errors import TaskKBError

TREE_SUFFIXES = (".xml", ".json")
STDIN = "-"


@dataclass(frozen=True, slots=True)
class Source:
    """One input: a file path, or standard input (``path is None``, ``name == "-"``)."""

    name: str
    path: str | None


def expand(inputs: Iterable[str], suffixes: tuple[str, ...] = TREE_SUFFIXES) -> Iterator[Source]:
    """Every tree file the inputs name, in a stable order, each once, as it is found.

    A directory is walked recursively for files with one of ``suffixes``; a pattern with
    ``*``, ``?`` or ``[`` is a glob (``**`` recursive); ``-`` is standard input; a plain file is
    taken whatever its suffix. A name that matches nothing is the user's mistake, raised
    here, before any file is given. Names are spelled as :class:`pathlib.Path` spells them
    (``./a//b.xml`` is ``a/b.xml``), built as plain strings: a ``Path`` per file is a
    measurable part of a bulk ingest. Files are given as the walk finds them, so nothing
    here grows with the number of files of one directory tree.
    """
    items: list[tuple[str, list[str]]] = []
    for item in inputs:
        if item == STDIN:
            items.append((item, []))
            continue
        if any(c in item for c in "*?["):
            matches = sorted(glob.glob(item, recursive=True))
            if not matches:
                raise TaskKBError(f"{item}: no file matches this pattern")
            candidates = [str(Path(m)) for m in matches]
        else:
            candidates = [str(Path(item))]
        for path in candidates:
            if not os.path.exists(path):
                raise TaskKBError(f"{path}: no such file or directory")
        items.append((item, candidates))
    # Only inputs that can name a file twice (several of them, or a glob, which may match a
    # directory and files inside it) need the set of files seen: one directory's walk
    # names each file once, and then nothing grows with the number of files.
    once = len(items) == 1 and len(items[0][1]) <= 1
    return _expanded(items, suffixes, None if once else set())


def _expanded(items: list[tuple[str, list[str]]], suffixes: tuple[str, ...],
              seen: set[str] | None) -> Iterator[Source]:
    for item, candidates in items:
        if item == STDIN:
            yield Source(STDIN, None)
            continue
        for path in candidates:
            files = _walk(path, suffixes) if os.path.isdir(path) else iter([path])
            for f in files:
                if seen is not None:
                    # abspath, not realpath: no system call per file (a file reached
                    # through a link is still stored once: its content hash is the same).
                    key = os.path.abspath(f)
                    if key in seen:
                        continue
                    seen.add(key)
                yield Source(f, f)


def _walk(root: str, suffixes: tuple[str, ...]) -> Iterator[str]:
    """The tree files under ``root``, directory by directory (each one's names sorted)."""
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        base = str(Path(dirpath))  # one Path per directory, as Path(dirpath) / name spells it
        for name in sorted(filenames):
            if name.lower().endswith(suffixes):
                yield name if base == "." else os.path.join(base, name)


def mean_file_bytes(sources: Sequence[Source], samples: int = 64) -> float:
    """The mean size of the files among ``sources``, from up to ``samples`` of them evenly
    spaced (0 when none can be looked at: standard input only, or files gone)."""
    files = [s.path for s in sources if s.path is not None]
    if not files:
        return 0.0
    n = min(samples, len(files))
    sizes = []
    for path in (files[i * len(files) // n] for i in range(n)):
        try:
            sizes.append(os.stat(path).st_size)
        except OSError:
            continue
    return sum(sizes) / len(sizes) if sizes else 0.0


def read_stdin(limit: int) -> bytes:
    """Standard input as bytes, refusing more than ``limit`` bytes."""
    data = sys.stdin.buffer.read(limit + 1)
    if len(data) > limit:
        raise TaskKBError(f"-: standard input is larger than the {limit}-byte limit")
    return data
