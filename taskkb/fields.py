"""A task's text fields: every word a behavior tree carries, for the lexical index.

The paper's methods see only the words of action IDs. Real trees carry their meaning in
more places, and :func:`tree_fields` reads all of them. A *profile* weighs them (how many
times a field's terms count; :data:`PROFILES`): ``text`` for free-text queries, ``tree`` for
tree queries (a file or a stored task), each a lexical index of its own. Chosen on the dev
corpora (docs/methods.md):

===============  ====  ====  ==============================================================
field            text  tree  what
===============  ====  ====  ==============================================================
``leaf``         3     3     words of action, condition and SubTree IDs (split as
                             :mod:`taskkb.text` splits IDs)
``whole``        4     1     each of those IDs whole (``computepathtopose``)
``control``      1     2     words of control-node and decorator IDs (``PipelineSequence``)
``tree``         1     3     words of the tree's ID (MoveIt Pro: "Close Gripper")
``name``         1     2     words of ``name`` attributes
``port``         1     1     words of port values (planner IDs, topics, prompts such as "a
                             red block"; numbers stay: "1 Hz")
``key``          1     2     words of port names (``planner_id``, ``server_name``)
``description``  1     1     ``_description`` and other free-text attributes
``comment``      1     2     XML comments inside the tree's ``<BehaviorTree>``, and for a
                             file's main (or only) tree those outside every tree
``edge``         0     3     each parent > child pair of IDs (``fallback>isbatterylow``):
                             how the tree is organised
===============  ====  ====  ==============================================================

Every word is lowercased, English stop words are dropped (:data:`taskkb.text.STOP_WORDS`),
and the rest is stemmed with the Snowball English stemmer (PyStemmer), so that "replans",
"replanning" and ``Replan`` meet. Queries go through the same analyzer.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Mapping
from functools import lru_cache
from typing import Any

from taskkb.formats.markup import scanned
from taskkb.text import STOP_WORDS, split_identifier
from taskkb.tree import Kind, Node, Tree
from taskkb.versions import FIELDS_VERSION as FIELDS_VERSION  # re-exported: its owner

PROFILES: Mapping[str, Mapping[str, int]] = {
    # Descriptions name what a tree does: its IDs count most.
    "text": {"leaf": 3, "whole": 4, "control": 1, "tree": 1, "name": 1, "port": 1, "key": 1,
             "description": 1, "comment": 1, "edge": 0},
    # Trees like a tree share its structure (parent > child pairs) and its conventions
    # (tree IDs, names, port names) as well as its actions.
    "tree": {"leaf": 3, "whole": 1, "control": 2, "tree": 3, "name": 2, "port": 1, "key": 2,
             "description": 1, "comment": 2, "edge": 3},
}
"""How much each field counts, for text queries and for tree queries (each is its own
lexical index; chosen on the dev corpora, docs/methods.md)."""
FIELD_NAMES = tuple(PROFILES["tree"])
UNSTEMMED = frozenset({"whole", "edge"})
DESCRIPTION_KEYS = frozenset({"_description", "description", "_doc", "doc", "_comment",
                              "comment", "_note", "note"})
MAX_QUERY_CHARS = 10_000

_LEAFY = frozenset({Kind.ACTION, Kind.CONDITION, Kind.SUBTREE})
_LEAFY_NAMES = frozenset(k.value for k in _LEAFY)


@lru_cache(maxsize=1)
def _stemmer() -> Any:
    import Stemmer

    return Stemmer.Stemmer("english")


@lru_cache(maxsize=262_144)
def _stem(word: str) -> str:
    return _stemmer().stemWord(word)


def analyze(words: Iterable[str]) -> list[str]:
    """Lowercased words -> index terms: stop words out, Snowball-stemmed."""
    return [_stem(w) for w in words if w not in STOP_WORDS]


def words_of(text: str) -> list[str]:
    """The words of any text (an ID, a value, a comment), split as IDs are, lowercased."""
    return list(_split(text))


@lru_cache(maxsize=262_144)  # IDs, names and values repeat across trees
def _split(text: str) -> tuple[str, ...]:
    return tuple(split_identifier(text))


def scan_comments(xml: str) -> tuple[dict[str | None, list[str]], int]:
    """The comments of a file by tree ID (None: the file's own) and its number of trees
    (see :func:`taskkb.formats.markup.scan_markup`)."""
    found = scanned(xml)
    return found.comments, found.trees


def comments_by_tree(xml: str) -> dict[str | None, list[str]]:
    """The comments of a file by tree (see :func:`scan_comments`)."""
    return scan_comments(xml)[0]


def tree_fields(tree: Tree | Node, tree_id: str = "", comments: Iterable[str] = ()
                ) -> dict[str, list[str]]:
    """The words of each field of a tree (before analysis; see the module doc)."""
    root = tree.root if isinstance(tree, Tree) else tree
    tid = tree.id if isinstance(tree, Tree) else tree_id
    f: dict[str, list[str]] = {name: [] for name in FIELD_NAMES}
    f["tree"] += words_of(tid)
    for _, node in root.walk():
        _node_fields(node.kind, node.id, node.name, node.ports, f)
        for child in node.children:
            f["edge"].append(f"{node.id.lower()}>{child.id.lower()}")
    for text in comments:
        f["comment"] += words_of(text)
    return f


def _node_fields(kind: Kind, node_id: str, name: str | None,
                 ports: Iterable[tuple[str, str]], f: dict[str, list[str]],
                 ports_only: bool = False) -> None:
    if not ports_only:
        if kind in _LEAFY:
            f["leaf"] += words_of(node_id)
            f["whole"].append(node_id.lower())
        else:
            f["control"] += words_of(node_id)
        if name:
            f["name"] += words_of(name)
    for key, value in ports:
        if key.lower() in DESCRIPTION_KEYS:
            f["description"] += words_of(value)
        else:
            f["key"] += words_of(key)
            f["port"] += words_of(value)


def json_fields(canonical_json: str, tree_id: str, comments: Iterable[str] = ()
                ) -> dict[str, list[str]]:
    """:func:`tree_fields` straight from a stored tree's canonical JSON (no Node objects)."""
    data = json.loads(canonical_json)
    f: dict[str, list[str]] = {name: [] for name in FIELD_NAMES}
    f["tree"] += words_of(tree_id)
    stack = [data["root"]]
    while stack:
        node = stack.pop()
        ports = node.get("ports") or {}
        items = ports.items() if isinstance(ports, dict) else ports
        _node_fields(Kind(node["kind"]), node["id"], node.get("name"), items, f)
        children = node.get("children") or ()
        parent = node["id"].lower()
        f["edge"] += [f"{parent}>{c['id'].lower()}" for c in children]
        stack.extend(reversed(children))
    for text in comments:
        f["comment"] += words_of(text)
    return f


def field_terms(fields: Mapping[str, list[str]], profile: str = "tree") -> Counter[str]:
    """Weighted term counts of a tree's fields under a profile (whole IDs and edges are not
    stemmed)."""
    weights = PROFILES[profile]
    counts: Counter[str] = Counter()
    for name, words in fields.items():
        weight = weights.get(name, 0)
        if not weight or not words:
            continue
        terms = [w for w in words if w] if name in UNSTEMMED else analyze(words)
        for term in terms:
            counts[term] += weight
    return counts


def tree_terms(tree: Tree, comments: Iterable[str] = (), profile: str = "tree"
               ) -> Counter[str]:
    """A tree's weighted index terms."""
    return field_terms(tree_fields(tree, comments=comments), profile)


def text_terms(text: str) -> Counter[str]:
    """A free-text query's terms (the same analyzer as the trees')."""
    return Counter(analyze(words_of(text)))


def surface_forms(text: str) -> dict[str, str]:
    """Each term of a text -> the first word that gave it (to show a stem as a word)."""
    out: dict[str, str] = {}
    for w in words_of(text):
        if w not in STOP_WORDS:
            out.setdefault(_stem(w), w)
    return out


def tree_surface_forms(tree: Tree | Node) -> dict[str, str]:
    """Each term of a tree -> a word that gave it."""
    out: dict[str, str] = {}
    for words in tree_fields(tree).values():
        for w in words:
            if w not in STOP_WORDS:
                out.setdefault(_stem(w), w)
                out.setdefault(w, w)
    return out


def task_comments(xml: str | None, tree_id: str, is_main: bool) -> list[str]:
    """A stored task's comments: its own tree's, and the file's for its main (or only)
    tree."""
    if not xml or "<!--" not in xml:
        return []
    found, trees = scan_comments(xml)
    own = list(found.get(tree_id, ()))
    if is_main or trees <= 1:
        own += found.get(None, [])
    return own


def stored_fields(tree_id: str, canonical_json: str, source_xml: str | None, is_main: bool
                  ) -> dict[str, list[str]]:
    """A stored task's fields, from its row."""
    return json_fields(canonical_json, tree_id, task_comments(source_xml, tree_id, is_main))


def stored_terms(tree_id: str, canonical_json: str, source_xml: str | None, is_main: bool,
                 profile: str = "tree") -> Counter[str]:
    """A stored task's weighted index terms, from its row."""
    return field_terms(stored_fields(tree_id, canonical_json, source_xml, is_main), profile)


class TermTable:
    """The distinct pieces of many trees (a node, a parent > child edge, a tree ID, a
    comment), each analysed once: a tree's term counts are the sum of its pieces', so a
    knowledge base of a million trees that share their nodes is analysed at the cost of
    its distinct nodes (:func:`taskkb.lexical.count_matrix` sums them with a sparse
    product)."""

    def __init__(self) -> None:
        self._ids: dict[tuple[Any, ...], int] = {}
        self.fields: list[dict[str, list[str]]] = []
        self._terms: dict[str, list[Counter[str]]] = {}

    def __len__(self) -> int:
        return len(self.fields)

    def _unit(self, key: tuple[Any, ...], field: str, words: Iterable[str]) -> int:
        found = self._ids.get(key)
        if found is None:
            found = self._ids[key] = len(self.fields)
            self.fields.append({field: list(words)})
        return found

    def _port(self, key: str, value: str) -> int:
        found = self._ids.get(("p", key, value))
        if found is None:
            f: dict[str, list[str]] = {name: [] for name in ("key", "port", "description")}
            _node_fields(Kind.CONTROL, "", None, ((key, value),), f, ports_only=True)
            found = self._ids["p", key, value] = len(self.fields)
            self.fields.append(f)
        return found

    def stored_units(self, tree_id: str, canonical_json: str, source_xml: str | None,
                     is_main: bool) -> list[int]:
        """The pieces of a stored task (with repeats), from its row."""
        data = json.loads(canonical_json)
        ids = self._ids
        units = [self._unit(("t", tree_id), "tree", words_of(tree_id))]
        stack = [data["root"]]
        while stack:
            node = stack.pop()
            kind, nid = node["kind"], node["id"]
            leafy = kind in _LEAFY_NAMES
            unit = ids.get(("i", leafy, nid))
            if unit is None:
                unit = self._unit(("i", leafy, nid), "leaf" if leafy else "control",
                                  words_of(nid))
                if leafy:
                    self.fields[unit]["whole"] = [nid.lower()]
            units.append(unit)
            name = node.get("name")
            if name:
                units.append(self._unit(("m", name), "name", words_of(name)))
            ports = node.get("ports")
            if ports:
                for key, value in (ports.items() if isinstance(ports, dict) else ports):
                    unit = ids.get(("p", key, value))
                    units.append(self._port(key, value) if unit is None else unit)
            children = node.get("children")
            if children:
                parent = nid.lower()
                for c in children:
                    edge = f"{parent}>{c['id'].lower()}"
                    unit = ids.get(("e", edge))
                    units.append(self._unit(("e", edge), "edge", (edge,))
                                 if unit is None else unit)
                stack.extend(reversed(children))
        for text in task_comments(source_xml, tree_id, is_main):
            units.append(self._unit(("c", text), "comment", words_of(text)))
        return units

    def terms(self, profile: str) -> list[Counter[str]]:
        """Each piece's weighted term counts under a profile (computed once per piece)."""
        done = self._terms.setdefault(profile, [])
        for f in self.fields[len(done):]:
            done.append(field_terms(f, profile))
        return done
