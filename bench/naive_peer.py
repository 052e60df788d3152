"""The naive peer: Cao & Lee's word method as a user would hand-write it, for the benchmarks.

Usage::

    python bench/naive_peer.py DB FILES_OR_DIRS...      # store every tree of the .xml files
    python bench/naive_peer.py --check [FILES_OR_DIRS]  # vectors against taskkb's `word`

For each ``.xml`` file (directories are walked, sorted): a plain ``lxml.etree.parse`` (with
``resolve_entities=False, no_network=True``), then for each ``<BehaviorTree>`` the paper's
Eq. (1)-(3), recursively, with numpy, one call per node:

* a leaf (an element without child elements) is Eq. (1): the mean of the GloVe vectors of
  its words, the ID (the tag, or the ``ID`` attribute of ``<Action ID=..>``-style tags) split
  on CamelCase, ``_`` and the like, lowercased, plus the words of an informative ``name``
  (not the ID again, not ``ID_12``); unknown words are skipped, no known word is zeros;
* a node with children is Eq. (2)-(3): ``sum_i exp(-i/5) * h_i / m``; a decorator needs no
  special case, since with one child this is the child itself (weight ``exp(0)/1 = 1``);
* ``<SubTree ID="X"/>`` is tree X of the same file when the file defines it, else a leaf
  with X's words; a childless control tag (an error for taskkb) is zeros.

Each tree is stored as one row (tree ID, source path, the file's XML text, as taskkb keeps
it per tree, or with ``--xml tree`` the tree's element only, and the float32 vector bytes)
of one SQLite table, with one commit per tree:
``sqlite3`` of the standard library with its default settings (rollback journal,
``synchronous=FULL``). Of taskkb it uses only the GloVe loader (and, for ``--check``, the
reader and the ``word`` method it is compared with).

It does less than ``taskkb ingest``: no canonical form or content hash, no duplicate
detection, no sub-tree reference table, no lexical (TF-IDF) or FAISS index, no validation of
node kinds, no v3 "tree ID as element name" sub-tree calls, and an ASCII-only word splitter
(a non-ASCII ID loses its non-ASCII letters).
"""

from __future__ import annotations

import argparse
import math
import re
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np
from lxml import etree

DECAY = 5.0
EXPLICIT = frozenset({"Action", "Condition", "Control", "Decorator", "SubTree", "SubTreePlus"})
SUBTREE_TAGS = frozenset({"SubTree", "SubTreePlus"})
# Control nodes and decorators of BehaviorTree.CPP (v3 and v4 spellings): zeros when
# childless (taskkb rejects such a file), never a leaf with words.
CONTROL_TAGS = frozenset({
    "Sequence", "SequenceStar", "SequenceWithMemory", "ReactiveSequence", "Fallback",
    "FallbackStar", "ReactiveFallback", "Parallel", "ParallelAll", "IfThenElse", "WhileDoElse",
    "Switch2", "Switch3", "Switch4", "Switch5", "Switch6", "ManualSelector", "PipelineSequence",
    "RoundRobin", "RecoveryNode", "Inverter", "ForceSuccess", "ForceFailure", "Repeat",
    "RetryUntilSuccessful", "RetryUntilSuccesful", "KeepRunningUntilFailure", "Timeout",
    "Delay", "RunOnce", "Precondition", "RateController", "DistanceController",
    "SpeedController", "GoalUpdater", "SingleTrigger", "Control", "Decorator",
})
SEPARATORS = re.compile(r"[\s_\-./:\\,;|()\[\]{}'\"`]+")
WORD = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|[0-9]+")
PLACEHOLDERS = frozenset({"", "unnamed", "noname", "none", "null", "node", "default"})

SCHEMA = """CREATE TABLE IF NOT EXISTS trees (
    id INTEGER PRIMARY KEY,
    tree_id TEXT NOT NULL,
    source TEXT NOT NULL,
    xml TEXT NOT NULL,
    vector BLOB NOT NULL
)"""


def split_words(text: str) -> list[str]:
    """CamelCase / snake / digits split, lowercased (``ComputePathToPose`` -> 4 words)."""
    return [w.lower() for chunk in SEPARATORS.split(text) for w in WORD.findall(chunk)]


def node_words(node_id: str, name: str | None) -> list[str]:
    """The ID's words, then the new words of an informative name."""
    words = split_words(node_id)
    if name is None or name.strip().lower() in PLACEHOLDERS:
        return words
    extra = split_words(name)
    if not extra or extra == words:
        return words
    k = len(words)
    if len(extra) > k and extra[:k] == words and all(w.isdigit() for w in extra[k:]):
        return words  # a generated default such as MoveBase_1
    return words + [w for i, w in enumerate(extra) if w not in words and w not in extra[:i]]


class Embedder:
    """Eq. (1)-(3) over one parsed file."""

    def __init__(self, wv) -> None:
        self.wv = wv
        self.dim = wv.dim

    def leaf(self, node_id: str, name: str | None) -> np.ndarray:
        """Eq. (1): mean of the known words' vectors (zeros when none is known)."""
        rows = [r for r in (self.wv.index(w) for w in node_words(node_id, name)) if r is not None]
        if not rows:
            return np.zeros(self.dim)
        return np.asarray(self.wv.vectors[rows], dtype=np.float64).mean(axis=0)

    def node(self, el, trees: dict, stack: tuple[str, ...]) -> np.ndarray:
        """The vector of one element, recursively (Eq. (2)-(3) for a node with children)."""
        kids = [c for c in el if isinstance(c.tag, str)]
        tag = el.tag
        node_id = el.get("ID", "") if tag in EXPLICIT else tag
        if tag in SUBTREE_TAGS:
            if node_id in trees and node_id not in stack:
                return self.tree(trees[node_id], trees, (*stack, node_id))
            if not kids:
                return self.leaf(node_id, el.get("name"))
        if not kids:
            if tag in CONTROL_TAGS or node_id in CONTROL_TAGS:
                return np.zeros(self.dim)
            return self.leaf(node_id, el.get("name"))
        m = len(kids)
        total = np.zeros(self.dim)
        for i, kid in enumerate(kids):
            total += math.exp(-i / DECAY) * self.node(kid, trees, stack) / m
        return total

    def tree(self, bt, trees: dict, stack: tuple[str, ...]) -> np.ndarray:
        """A ``<BehaviorTree>``'s vector: its top node's."""
        kids = [c for c in bt if isinstance(c.tag, str)]
        return self.node(kids[0], trees, stack) if kids else np.zeros(self.dim)


PARSER = etree.XMLParser(resolve_entities=False, no_network=True)


def file_trees(path: Path, emb: Embedder):
    """``(tree_id, vector float32, element)`` for each ``<BehaviorTree>`` of a file."""
    doc = etree.parse(str(path), PARSER)
    bts = doc.getroot().findall("BehaviorTree")
    trees = {}
    for n, bt in enumerate(bts):
        trees.setdefault(bt.get("ID") or f"BehaviorTree_{n}", bt)
    for tree_id, bt in trees.items():
        yield tree_id, emb.tree(bt, trees, (tree_id,)).astype(np.float32), bt


def inputs(args: list[str]) -> list[Path]:
    """The .xml files named, directories walked in sorted order."""
    out: list[Path] = []
    for a in args:
        p = Path(a)
        out.extend(sorted(p.rglob("*.xml")) if p.is_dir() else [p])
    return out


def ingest(db: str, paths: list[str], keep: str = "file") -> int:
    from taskkb.encoders import load_word_vectors

    start = time.perf_counter()
    emb = Embedder(load_word_vectors())
    conn = sqlite3.connect(db)  # default settings: rollback journal, synchronous=FULL
    conn.execute(SCHEMA)
    conn.commit()
    files = inputs(paths)
    t0 = time.perf_counter()
    stored = 0
    for path in files:
        xml = path.read_text(encoding="utf-8")
        for tree_id, vec, bt in file_trees(path, emb):
            text = (xml if keep == "file"
                    else etree.tostring(bt, encoding="unicode", with_tail=False))
            conn.execute("INSERT INTO trees (tree_id, source, xml, vector) VALUES (?, ?, ?, ?)",
                         (tree_id, str(path), text, vec.tobytes()))
            conn.commit()  # one commit per tree
            stored += 1
    took = time.perf_counter() - t0
    conn.close()
    print(f"files read      {len(files)}")
    print(f"trees stored    {stored}")
    print(f"seconds         {took:.2f} (plus {t0 - start:.2f} s model load and setup)")
    print(f"trees/s         {stored / took if took else 0:.0f}")
    return 0


def check(paths: list[str]) -> int:
    """Compare each tree's vector with taskkb's ``word`` method (cosine within 1e-4)."""
    from taskkb.encoders import load_word_vectors
    from taskkb.formats import read_file
    from taskkb.methods import get_method

    emb = Embedder(load_word_vectors())
    method = get_method("word")
    worst_cos, worst_abs, n, bad, skipped = 1.0, 0.0, 0, 0, 0
    for path in inputs(paths or [str(Path(__file__).resolve().parents[1]
                                      / "corpus/train/cooking/c01_slice_salmon.xml")]):
        try:
            doc = read_file(path)
            mine = {t: v for t, v, _ in file_trees(path, emb)}
        except Exception as exc:  # a file either reader refuses is skipped
            skipped += 1
            print(f"skipped {path}: {type(exc).__name__}: {str(exc)[:100]}")
            continue
        batch = method.embed(list(doc.trees))
        for t, ref in zip(doc.trees, batch.vectors, strict=True):
            v = mine[t.id].astype(np.float64)
            r = np.asarray(ref, dtype=np.float64)
            nv, nr = np.linalg.norm(v), np.linalg.norm(r)
            cos = 1.0 if nv == nr == 0 else float(v @ r / (nv * nr)) if nv and nr else 0.0
            diff = float(np.max(np.abs(v - r)))
            worst_cos, worst_abs, n = min(worst_cos, cos), max(worst_abs, diff), n + 1
            if cos < 1 - 1e-4:
                bad += 1
                print(f"MISMATCH {path} {t.id}: cosine {cos:.6f}")
    print(f"checked {n} trees: worst cosine {worst_cos:.8f}, worst |difference| "
          f"{worst_abs:.2e}; {bad} outside 1e-4; {skipped} files skipped")
    return 1 if bad or not n else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="compare with taskkb's word method on the files given (default: "
                    "one corpus file) instead of storing")
    ap.add_argument("--xml", choices=("file", "tree"), default="file",
                    help="the XML text kept per tree: the whole file's, as taskkb keeps it "
                    "(default), or the <BehaviorTree> element's only")
    ap.add_argument("args", nargs="*", metavar="DB FILES_OR_DIRS")
    a = ap.parse_args()
    if a.check:
        return check(a.args)
    if len(a.args) < 2:
        ap.error("give a database path and at least one file or directory")
    return ingest(a.args[0], a.args[1:], a.xml)


if __name__ == "__main__":
    sys.exit(main())
