"""The ``typed`` method: the paper's vector, plus a structure block that binds node semantics.

The paper handles Sequence and Action nodes only. ``typed`` keeps its vector exactly (Eq. (1)
for a leaf's words, Eq. (3)'s ``p(i)/m`` weights) as the first half of a vector twice as long,
and records in the second half what a real tree says beyond it, linearly in the leaf vectors:

* **Roles.** A Fallback, a Parallel node, any other control node (``IfThenElse``,
  ``Switch3``, custom controls), each decorator family and the Condition leaf have a *role*
  (:data:`ROLES`, :func:`role_of`; decorators by :data:`DECORATOR_FAMILIES`, else by a keyword
  of their ID, else the generic ``decorator``). Sequence nodes of every flavour, Actions and
  SubTree references have none.
* **Binding by rotation.** A role is a fixed orthogonal map ``R_r``: a rotation by ``angle``
  (default a right angle) in each plane ``(2b, 2b+1)`` of the word space, with a per-role,
  per-plane sign from a seeded generator. A node with role ``r`` applies ``R_r`` to all below
  it (a condition: to its own words). All ``R_r`` turn the same planes, so they commute and
  compose by adding angles: a leaf's map is ``R(c) = prod_r R_r^{c_r}``, ``c_r`` the number of
  nodes of role ``r`` on its path (the condition itself included).
* **The vector.** ``h = [a ; s]`` with ``a = sum_leaf w v`` the word method's vector and
  ``s = strength * sum_leaf w (R(c) - I) v`` (plus, when ``marker > 0``, a seeded unit vector
  per role node, ``marker`` mean word norms long, weighted like a leaf: it records a role
  even over unknown words). On a tree of Sequence and Action nodes only, ``c = 0`` everywhere:
  ``s = 0`` and ``a`` is the paper's vector, so every angle and magnitude of the paper holds.

Why this form (docs/methods.md has the measurements): rotating the leaf vectors in place
(``h = sum w R(c) v``) also tells the kinds apart, but it misaligns the same words under
different structures and cost retrieval and separation on the real corpora; keeping the
paper's vector intact and adding the structure beside it does not.

**Transfer.** The sub-tree at a path enters its tree as ``F @ h_sub`` with
``F = w [[I, 0], [strength (R_p - I), R_p]]``, ``w`` the word method's product of ``p(i)/m``
and ``R_p = R(c)`` for the roles of the path's strict ancestors (:meth:`TypedMethod.path_map`,
:meth:`TypedMethod.to_context`). When no ancestor has a role, ``F = w I``: the word method's
scalar ``k = 1 / w`` is then exact (:meth:`TypedMethod.path_is_scalar`).

Batching: one Python pass over the nodes collects ``(tree, phrase or marker, role counts,
weight)`` terms; phrase vectors are the word method's sparse products; each distinct
``(phrase, role counts)`` item is rotated once, vectorised over all items; the trees are two
sparse products over the items. No numpy call per node.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from taskkb.catalog import canonical_id
from taskkb.methods.base import EmbeddingBatch, TreeLike, root_of
from taskkb.methods.word import DEFAULT_DECAY, TextQuery, phrase_vectors, text_vectors, tree_oov
from taskkb.methods.word import path_weight as word_path_weight
from taskkb.text import DEFAULT_RULE, TextRule, split_identifier
from taskkb.tree import Kind, Node, Path, parse_path

if TYPE_CHECKING:
    import numpy as np

    from taskkb.encoders.identity import ModelIdentity
    from taskkb.encoders.words import WordVectors

TYPED_VERSION = "typed/1"
DEFAULT_ANGLE = math.pi / 2
DEFAULT_STRENGTH = 0.25
DEFAULT_MARKER = 0.0
DEFAULT_SEED = 20240607

#: The roles, in the order of their bits in a role-count key.
ROLES: tuple[str, ...] = (
    "fallback",   # Fallback, ReactiveFallback, RecoveryNode, RoundRobin, ...
    "parallel",   # Parallel, ParallelAll
    "control",    # any other control node: IfThenElse, WhileDoElse, Switch*, custom
    "condition",  # a Condition leaf (applied to its own words)
    "invert",     # Inverter
    "force",      # ForceSuccess, ForceFailure
    "retry",      # RetryUntilSuccessful
    "repeat",     # Repeat, KeepRunningUntilFailure, Loop*, ConsumeQueue
    "timing",     # Timeout, Delay, RateController, DistanceController, SpeedController
    "guard",      # Precondition, RunOnce, SingleTrigger, SkipUnlessUpdated, BlackboardCheck*
    "decorator",  # any other decorator (GoalUpdater, custom decorators)
)
ROLE_INDEX = {name: i for i, name in enumerate(ROLES)}

#: Decorator families by canonical (v4) ID.
DECORATOR_FAMILIES: dict[str, str] = {
    "Inverter": "invert",
    "ForceSuccess": "force",
    "ForceFailure": "force",
    "RetryUntilSuccessful": "retry",
    "Repeat": "repeat",
    "KeepRunningUntilFailure": "repeat",
    "LoopInt": "repeat",
    "LoopDouble": "repeat",
    "LoopString": "repeat",
    "LoopBool": "repeat",
    "ConsumeQueue": "repeat",
    "Timeout": "timing",
    "Delay": "timing",
    "RateController": "timing",
    "DistanceController": "timing",
    "SpeedController": "timing",
    "Precondition": "guard",
    "SkipUnlessUpdated": "guard",
    "WaitValueUpdate": "guard",
    "RunOnce": "guard",
    "SingleTrigger": "guard",
    "BlackboardCheckInt": "guard",
    "BlackboardCheckDouble": "guard",
    "BlackboardCheckString": "guard",
    "BlackboardCheckBool": "guard",
    "GoalUpdatedController": "guard",
    "PathLongerOnApproach": "guard",
}

#: For decorators not in the table: the first family whose keyword is among the ID's words.
FAMILY_KEYWORDS: tuple[tuple[str, frozenset[str]], ...] = (
    ("invert", frozenset({"inverter", "invert", "not", "negate", "negation"})),
    ("force", frozenset({"force", "always"})),
    ("retry", frozenset({"retry", "retries", "recovery"})),
    ("repeat", frozenset({"repeat", "loop", "keep", "forever", "until"})),
    ("timing", frozenset({"timeout", "delay", "rate", "throttle", "timer", "speed",
                          "distance"})),
    ("guard", frozenset({"precondition", "once", "trigger", "check", "guard", "if", "when",
                         "updated", "skip"})),
)

_KIND_ROLE = {
    Kind.FALLBACK: ROLE_INDEX["fallback"],
    Kind.PARALLEL: ROLE_INDEX["parallel"],
    Kind.CONTROL: ROLE_INDEX["control"],
    Kind.CONDITION: ROLE_INDEX["condition"],
}
_BITS = 32  # bits per role count in an integer key: counts up to 2**32 - 1


def decorator_family(node_id: str) -> str:
    """The family of a decorator ID: the table, else a keyword of its words, else
    ``"decorator"``."""
    family = DECORATOR_FAMILIES.get(canonical_id(node_id))
    if family is not None:
        return family
    words = set(split_identifier(node_id))
    for name, keywords in FAMILY_KEYWORDS:
        if words & keywords:
            return name
    return "decorator"


_role_cache: dict[tuple[Kind, str], int | None] = {}


def role_of(node: Node) -> int | None:
    """The index (in :data:`ROLES`) of the role a node binds, or ``None`` (Sequence flavours,
    Actions, SubTree references)."""
    key = (node.kind, node.id)
    try:
        return _role_cache[key]
    except KeyError:
        pass
    if node.kind is Kind.DECORATOR:
        role: int | None = ROLE_INDEX[decorator_family(node.id)]
    else:
        role = _KIND_ROLE.get(node.kind)
    if len(_role_cache) < 65536:
        _role_cache[key] = role
    return role


def _bump(key: int, role: int) -> int:
    return key + (1 << (_BITS * role))


def role_counts(key: int) -> list[int]:
    """Decode an integer role-count key into counts per role (in :data:`ROLES` order)."""
    mask = (1 << _BITS) - 1
    return [(key >> (_BITS * r)) & mask for r in range(len(ROLES))]


@dataclass(frozen=True, slots=True)
class TypedTerms:
    """A tree as weighted terms: ``phrases[i] = (words, weight, key)`` and
    ``markers[j] = (role, weight, key)``, ``key`` an integer role-count key."""

    phrases: list[tuple[tuple[str, ...], float, int]] = field(default_factory=list)
    markers: list[tuple[int, float, int]] = field(default_factory=list)


def typed_terms(
    node: Node, decay: float = DEFAULT_DECAY, rule: TextRule = DEFAULT_RULE
) -> TypedTerms:
    """The tree's vector as a sum of rotated, weighted phrase and marker terms.

    The weights are the word method's (:func:`taskkb.methods.word.leaf_terms`) computed the
    same way; the key of a term counts the roles above it (a condition's own role included
    in its phrase's key, not in its marker's).
    """
    out = TypedTerms()
    phrases, markers = out.phrases, out.markers
    cond = ROLE_INDEX["condition"]
    cond_bit = 1 << (_BITS * cond)
    action, condition = Kind.ACTION, Kind.CONDITION
    decorator, subtree = Kind.DECORATOR, Kind.SUBTREE
    words = rule.words
    stack: list[tuple[Node, float, int]] = [(node, 1.0, 0)]
    exp = math.exp
    while stack:
        current, weight, key = stack.pop()
        kind = current.kind
        kids = current.children
        if kind is action or (kind is subtree and not kids):
            phrases.append((words(current), weight, key))
            continue
        if kind is condition:
            phrases.append((words(current), weight, key + cond_bit))
            markers.append((cond, weight, key))
            continue
        role = role_of(current)
        if role is not None:
            markers.append((role, weight, key))
            key += 1 << (_BITS * role)
        if not kids:
            continue
        if kind is decorator or kind is subtree:
            stack.append((kids[0], weight, key))
            continue
        share = weight / len(kids)
        for i, child in enumerate(kids):
            stack.append((child, share * exp(-i / decay), key))
    return out


def path_key(tree: TreeLike, path: str | Path) -> int:
    """The role-count key of the strict ancestors of the node at ``path``."""
    node = root_of(tree)
    key = 0
    for i in parse_path(path):
        if i >= len(node.children):
            raise IndexError(f"no child {i} under {node.id!r}")
        role = role_of(node)
        if role is not None:
            key = _bump(key, role)
        node = node.children[i]
    return key


@dataclass
class TypedMethod:
    """The paper's vector and a structure block (see the module doc).

    Args:
        vectors: the word vectors (default: GloVe 6B 50d, loaded on first use).
        decay: the ``5`` of ``p(i) = exp(-i/5)``.
        rule: how node words are made.
        angle: the rotation of one role in each plane, in radians.
        strength: the scale of the structure block against the paper's block.
        marker: a role marker's length in mean word-vector norms (0: no markers).
        seed: the seed of the role signs and marker directions.
        text_query: how :meth:`embed_text` embeds free text's word block: ``"sif"`` (default)
            or ``"flat"`` (see :func:`taskkb.methods.word.text_vectors`). Queries only: not in
            :meth:`parameters`, so stored vectors and the identity do not depend on it.
    """

    vectors: WordVectors | None = None
    decay: float = DEFAULT_DECAY
    rule: TextRule = DEFAULT_RULE
    angle: float = DEFAULT_ANGLE
    strength: float = DEFAULT_STRENGTH
    marker: float = DEFAULT_MARKER
    seed: int = DEFAULT_SEED
    name: str = "typed"
    text_query: TextQuery = "sif"
    _tables: tuple[np.ndarray, np.ndarray] | None = field(
        default=None, init=False, repr=False, compare=False)
    _identity: ModelIdentity | None = field(
        default=None, init=False, repr=False, compare=False)

    linear = True  # linear in the leaf vectors: transfer arithmetic is exact (see path_map)
    parallel = True  # numpy and scipy only: safe to run in forked ingest workers

    def _wv(self) -> WordVectors:
        if self.vectors is None:
            from taskkb.encoders import load_word_vectors

            self.vectors = load_word_vectors()
        return self.vectors

    @property
    def word_dim(self) -> int:
        """The word vectors' dimension: the length of each block."""
        return self._wv().dim

    @property
    def dim(self) -> int:
        """Twice the word vectors' dimension: ``[paper's vector ; structure]``."""
        return 2 * self._wv().dim

    def parameters(self) -> dict[str, object]:
        """Everything besides the word model that determines the vectors."""
        return {
            "version": TYPED_VERSION,
            "decay": self.decay,
            "angle": self.angle,
            "strength": self.strength,
            "marker": self.marker,
            "seed": self.seed,
            "roles": list(ROLES),
            "families": DECORATOR_FAMILIES,
            "keywords": [[n, sorted(k)] for n, k in FAMILY_KEYWORDS],
            "rule": {"name_policy": self.rule.name_policy, "lowercase": self.rule.lowercase},
        }

    @property
    def identity(self) -> ModelIdentity:
        """``typed:<word model>``; its checksum covers the word model's and the parameters."""
        if self._identity is None:
            from taskkb.encoders.identity import ModelIdentity

            base = self._wv().identity
            text = json.dumps({"word_model": base.as_dict(), "typed": self.parameters()},
                              sort_keys=True, separators=(",", ":"))
            digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
            self._identity = ModelIdentity(f"typed:{base.name}", 2 * base.dim, digest)
        return self._identity

    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``(theta, markers)``: per-role plane angles ``(R, d // 2)`` and the scaled marker
        vectors ``(R, d)``, ``d`` the word dimension. Seeded with NumPy's legacy
        ``RandomState``, whose streams NumPy keeps fixed across releases."""
        if self._tables is None:
            import numpy as np

            wv = self._wv()
            d, n_roles = wv.dim, len(ROLES)
            rng = np.random.RandomState(self.seed)
            signs = rng.randint(0, 2, size=(n_roles, d // 2)) * 2 - 1
            theta = signs.astype(np.float64) * self.angle
            gauss = rng.standard_normal((d, n_roles))
            if d >= n_roles:
                q, _ = np.linalg.qr(gauss)
                directions = q.T
            else:
                directions = (gauss / np.linalg.norm(gauss, axis=0)).T
            sample = np.asarray(wv.vectors[: min(10_000, len(wv))], dtype=np.float64)
            scale = float(np.linalg.norm(sample, axis=1).mean()) if len(sample) else 1.0
            self._tables = (theta, np.ascontiguousarray(directions * (self.marker * scale)))
        return self._tables

    def _rotate(self, x: np.ndarray, keys: Sequence[int]) -> np.ndarray:
        """Rows of ``x`` (``(n, d)`` float64), row ``i`` turned by ``R(keys[i])``."""
        import numpy as np

        theta, _ = self.tables()
        if not any(keys):
            return x.copy()
        unique: dict[int, int] = {}
        index = np.fromiter((unique.setdefault(k, len(unique)) for k in keys), dtype=np.int64,
                            count=len(keys))
        counts = np.array([role_counts(k) for k in unique], dtype=np.float64)
        angles = (counts @ theta)[index]
        cos, sin = np.cos(angles), np.sin(angles)
        nb = theta.shape[1]
        out = x.copy()
        even, odd = x[:, 0 : 2 * nb : 2], x[:, 1 : 2 * nb : 2]
        out[:, 0 : 2 * nb : 2] = cos * even - sin * odd
        out[:, 1 : 2 * nb : 2] = sin * even + cos * odd
        return out

    def embed(self, trees: Sequence[TreeLike]) -> EmbeddingBatch:
        """Embed a batch: one Python pass over the nodes, then vectorised products."""
        import numpy as np
        from scipy import sparse

        wv = self._wv()
        _, marker_vectors = self.tables()
        use_markers = self.marker != 0 and self.strength != 0
        phrase_ids: dict[tuple[str, ...], int] = {}
        item_ids: dict[tuple[int, int], int] = {}  # (base, key) -> item; markers: base < 0
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        tree_phrases: list[set[int]] = []
        for t, tree in enumerate(trees):
            terms = typed_terms(root_of(tree), self.decay, self.rule)
            seen: set[int] = set()
            for words, weight, key in terms.phrases:
                pid = phrase_ids.setdefault(words, len(phrase_ids))
                seen.add(pid)
                rows.append(t)
                cols.append(item_ids.setdefault((pid, key), len(item_ids)))
                vals.append(weight)
            if use_markers:
                for role, weight, key in terms.markers:
                    rows.append(t)
                    cols.append(item_ids.setdefault((-1 - role, key), len(item_ids)))
                    vals.append(weight)
            tree_phrases.append(seen)

        phrase_vectors, phrase_oov, phrase_known = self._phrase_vectors(list(phrase_ids))
        n, d = len(trees), wv.dim
        bases = np.fromiter((b for b, _ in item_ids), dtype=np.int64, count=len(item_ids))
        keys = [k for _, k in item_ids]
        is_phrase = bases >= 0
        plain = np.zeros((len(item_ids), d), dtype=np.float64)
        plain[is_phrase] = phrase_vectors[bases[is_phrase]]
        # Structure items: (R(c) - I) v for phrases (exactly 0 when c = 0), R(c) e for markers.
        structure = self._rotate(plain, keys) - plain
        if use_markers:
            marks = ~is_phrase
            structure[marks] = self._rotate(marker_vectors[-1 - bases[marks]],
                                            [k for k, m in zip(keys, marks, strict=True) if m])
        tree_matrix = sparse.csr_matrix((vals, (rows, cols)), shape=(n, len(item_ids)))
        vectors = np.zeros((n, 2 * d), dtype=np.float32)
        if len(item_ids):
            vectors[:, :d] = tree_matrix @ plain
            vectors[:, d:] = self.strength * (tree_matrix @ structure)

        oov, empty = tree_oov(tree_phrases, phrase_oov, phrase_known)
        return EmbeddingBatch(self.name, self.identity, vectors, oov, empty,
                              [() for _ in trees])

    def _phrase_vectors(
        self, phrases: list[tuple[str, ...]]
    ) -> tuple[np.ndarray, list[tuple[str, ...]], list[bool]]:
        """Eq. (1) for each phrase (see :func:`taskkb.methods.word.phrase_vectors`)."""
        return phrase_vectors(self._wv(), phrases)

    def embed_one(self, tree: TreeLike) -> EmbeddingBatch:
        """Embed a single tree (a batch of one)."""
        return self.embed([tree])

    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        """Free-text queries: ``[the word method's query vector ; 0]`` (see
        :func:`taskkb.methods.word.text_vectors`; ``"flat"`` is Eq. (1) over all its words)."""
        import numpy as np

        vectors = text_vectors(self._wv(), texts, self.text_query)
        out = np.zeros((len(texts), self.dim), dtype=np.float32)
        out[:, : self.word_dim] = vectors
        return out

    # -- transfer ---------------------------------------------------------------------------

    def path_weight(self, tree: TreeLike, path: str | Path) -> float:
        """The scalar part ``w`` of the sub-tree's factor: the word method's product of
        ``p(i)/m``. Alone it is the exact factor only when :meth:`path_is_scalar`; in
        general use :meth:`path_map` or :meth:`to_context`."""
        return word_path_weight(tree, path, self.decay)

    def path_is_scalar(self, tree: TreeLike, path: str | Path) -> bool:
        """True when no strict ancestor of ``path`` has a role: the factor is ``w * I``."""
        return path_key(tree, path) == 0 or self.strength == 0

    def path_map(self, tree: TreeLike, path: str | Path) -> np.ndarray:
        """The exact factor ``F`` (``(dim, dim)``): ``h_tree = F @ h_sub + (the rest)``."""
        import numpy as np

        return self.to_context(tree, path, np.eye(self.dim)).T

    def to_context(self, tree: TreeLike, path: str | Path, vectors: np.ndarray) -> np.ndarray:
        """Sub-tree vectors (``(dim,)`` or ``(n, dim)``) as they enter ``tree`` at ``path``:
        ``F @ h`` for each (see :meth:`path_map`)."""
        import numpy as np

        arr = np.asarray(vectors, dtype=np.float64)
        rows = arr.reshape(-1, self.dim)
        d = self.word_dim
        a, s = rows[:, :d], rows[:, d:]
        key = path_key(tree, path)
        w = self.path_weight(tree, path)
        keys = [key] * len(rows)
        rot_a = self._rotate(a, keys)
        out = np.empty_like(rows)
        out[:, :d] = w * a
        out[:, d:] = w * (self.strength * (rot_a - a) + self._rotate(s, keys))
        return out.reshape(arr.shape)


__all__ = [
    "DECORATOR_FAMILIES",
    "DEFAULT_ANGLE",
    "DEFAULT_MARKER",
    "DEFAULT_STRENGTH",
    "ROLES",
    "TypedMethod",
    "TypedTerms",
    "decorator_family",
    "path_key",
    "role_counts",
    "role_of",
    "typed_terms",
]
