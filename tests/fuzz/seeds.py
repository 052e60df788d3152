"""Seed corpora for the fuzz harnesses, built at run time into a work directory.

Nothing is copied into the repository: the seeds are the real corpora
(``../shared/corpora``, when present, symlink or not) and the bundled ``corpus/``, copied
into a directory given (or a fresh temporary one), plus a few hand-made inputs for the
corners (empty, BOM, DOCTYPE, deep nesting, comments with ``--``). The JSON harness gets
the same trees converted to canonical JSON by taskkb's own writer, as real JSON seeds do
not exist. Crash inputs already found (``tests/fuzz/crashes/<target>/``) are seeds too.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
CORPORA = REPO.parent / "shared" / "corpora"
BUNDLED = REPO / "corpus"
CRASHES = HERE / "crashes"
MAX_SEED = 256 * 1024  # larger files would only slow every mutation down

HANDMADE_XML = (
    b"",
    b"\xef\xbb\xbf<root><BehaviorTree ID='T'><A/></BehaviorTree></root>",
    b"<!DOCTYPE root [<!ENTITY a 'b'>]><root/>",
    b"<root BTCPP_format='4'><!-- a -- b --><BehaviorTree ID='T'><Sequence><A/><B/>"
    b"</Sequence></BehaviorTree></root>",
    b"<root>" + b"<Sequence>" * 300 + b"</Sequence>" * 300 + b"</root>",
    b"<root main_tree_to_execute='M'><BehaviorTree ID='M'><SubTree ID='S' x='{y}'/>"
    b"</BehaviorTree><BehaviorTree ID='S'><Repeat num_cycles='3'><Inverter><C/></Inverter>"
    b"</Repeat></BehaviorTree><TreeNodesModel><Condition ID='C'/></TreeNodesModel></root>",
    b"<root><include path='other.xml'/><BehaviorTree ID='T'><Parallel success_count='1'>"
    b"<A/><B/></Parallel></BehaviorTree></root>",
)
HANDMADE_JSON = (
    b"",
    b"[]",
    b'{"trees": [], "main": 1}',
    b'{"format":"taskkb-tree/1","id":"T","root":{"kind":"Action","id":"\\ud800"}}',
    b"[" * 2000 + b"]" * 2000,
    b'{"id":"T","root":{"kind":"Sequence","id":"Sequence","children":[{"kind":"Action",'
    b'"id":"A","ports":{"p":"1"}}]}}',
)


def _files(root: Path, suffixes: tuple[str, ...]) -> Iterator[Path]:
    if not root.is_dir():
        return
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        dirnames.sort()
        for name in sorted(filenames):
            if name.lower().endswith(suffixes):
                yield Path(dirpath) / name


def _put(folder: Path, data: bytes) -> bool:
    if len(data) > MAX_SEED:
        return False
    (folder / hashlib.sha1(data).hexdigest()).write_bytes(data)
    return True


def xml_sources() -> Iterator[bytes]:
    """The bytes of every real and bundled XML file (real corpora first)."""
    for root in (CORPORA, BUNDLED):
        for path in _files(root, (".xml",)):
            yield path.read_bytes()


def build(target: str, workdir: str | os.PathLike[str] | None = None) -> Path:
    """A directory of seeds for ``target`` (``xml``, ``json`` or ``tick``); returns it."""
    base = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="taskkb-fuzz-"))
    folder = base / f"seeds-{target}"
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    if target in ("xml", "tick"):
        for data in (*xml_sources(), *HANDMADE_XML):
            count += _put(folder, data)
    elif target == "json":
        from taskkb.errors import FormatError
        from taskkb.formats import read_text, write_json

        for data in xml_sources():
            try:
                doc = read_text(data, fmt="xml")
                count += _put(folder, write_json(list(doc.trees)).encode("utf-8"))
            except FormatError:
                continue
        for path in _files(BUNDLED, (".json",)):
            count += _put(folder, path.read_bytes())
        for data in HANDMADE_JSON:
            count += _put(folder, data)
    else:
        raise ValueError(f"unknown fuzz target {target!r}")
    for path in _files(CRASHES / target, ("",)):
        count += _put(folder, path.read_bytes())
    if not count:
        raise RuntimeError(f"no seed for {target}")
    return folder
