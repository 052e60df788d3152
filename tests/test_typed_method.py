"""The typed method: the paper's vector kept, node semantics told apart, exact transfer.

The references here are independent of the batch code: the word method for the paper's
block, and a per-node recursion with explicit rotation matrices for the structure block.
"""

from __future__ import annotations

import math
import random
import time
from pathlib import Path

import numpy as np
import pytest

from taskkb.methods import METHOD_NAMES, get_method
from taskkb.methods.typed import ROLE_INDEX, TypedMethod, decorator_family, role_of
from taskkb.methods.word import WordMethod
from taskkb.similarity import angular_similarity
from taskkb.tree import Kind, Node, Tree

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"


@pytest.fixture(scope="module")
def word() -> WordMethod:
    return WordMethod()


@pytest.fixture(scope="module")
def typed(word: WordMethod) -> TypedMethod:
    return TypedMethod(vectors=word._wv())


@pytest.fixture(scope="module")
def typed_markers(word: WordMethod) -> TypedMethod:
    return TypedMethod(vectors=word._wv(), marker=0.3)


def act(name: str) -> Node:
    return Node(Kind.ACTION, name)


def cond(name: str) -> Node:
    return Node(Kind.CONDITION, name)


def node(kind: Kind, ident: str, *children: Node) -> Node:
    return Node(kind, ident, children=children)


def seq(*children: Node) -> Node:
    return node(Kind.SEQUENCE, "Sequence", *children)


def deco(ident: str, child: Node) -> Node:
    return node(Kind.DECORATOR, ident, child)


def vec(method, n: Node) -> np.ndarray:
    return method.embed([Tree("T", n)]).vectors[0].astype(np.float64)


def random_seq_tree(rng: random.Random, depth: int = 0) -> Node:
    words = ["pick", "place", "weld", "seam", "cut", "onion", "wrap", "film", "move", "base"]
    if depth >= 4 or rng.random() < 0.35:
        return act("".join(w.title() for w in rng.sample(words, rng.randint(1, 3))))
    ident = rng.choice(["Sequence", "ReactiveSequence", "SequenceStar", "PipelineSequence"])
    return node(Kind.SEQUENCE, ident,
                *(random_seq_tree(rng, depth + 1) for _ in range(rng.randint(1, 5))))


def random_tree(rng: random.Random, depth: int = 0) -> Node:
    """Every kind: actions, conditions, unresolved and resolved sub-trees, all controls,
    decorators of several families, childless controls."""
    words = ["pick", "place", "weld", "seam", "cut", "onion", "wrap", "film", "move", "base",
             "battery", "goal", "zzqxunknown"]
    if depth >= 4 or rng.random() < 0.3:
        ident = "".join(w.title() for w in rng.sample(words, rng.randint(1, 3)))
        kind = rng.choice([Kind.ACTION, Kind.ACTION, Kind.CONDITION, Kind.SUBTREE])
        return Node(kind, ident)
    kind = rng.choice([Kind.SEQUENCE, Kind.FALLBACK, Kind.PARALLEL, Kind.CONTROL,
                       Kind.DECORATOR, Kind.DECORATOR, Kind.SUBTREE])
    if kind is Kind.DECORATOR:
        ident = rng.choice(["Inverter", "RetryUntilSuccesful", "Repeat", "Timeout",
                            "RateController", "ForceSuccess", "RunOnce", "GoalUpdater"])
        return deco(ident, random_tree(rng, depth + 1))
    if kind is Kind.SUBTREE:
        return node(kind, "Inner", random_tree(rng, depth + 1))
    ident = {Kind.SEQUENCE: "Sequence", Kind.FALLBACK: "Fallback", Kind.PARALLEL: "Parallel",
             Kind.CONTROL: "IfThenElse"}[kind]
    return node(kind, ident, *(random_tree(rng, depth + 1) for _ in range(rng.randint(0, 4))))


# -- the paper's vector -------------------------------------------------------------------


def test_registered():
    assert "typed" in METHOD_NAMES
    m = get_method("typed", strength=0.5)
    assert isinstance(m, TypedMethod) and m.strength == 0.5


def test_paper_vectors_unchanged_on_sequence_action_trees(word, typed):
    rng = random.Random(11)
    trees = [random_seq_tree(rng) for _ in range(80)]
    w = word.embed(trees).vectors
    t = typed.embed(trees).vectors
    d = word.dim
    assert t.shape == (len(trees), 2 * d)
    np.testing.assert_allclose(t[:, :d], w, rtol=0, atol=1e-7)
    assert np.all(t[:, d:] == 0)  # the structure block is exactly zero
    # So every angle and magnitude the paper reports is the same.
    for i in range(0, 20, 2):
        assert angular_similarity(t[i], t[i + 1]) == pytest.approx(
            angular_similarity(w[i], w[i + 1]), abs=1e-6)
    assert typed.embed(trees).oov == word.embed(trees).oov


def test_free_text_is_the_word_methods_padded(word, typed):
    t = typed.embed_text(["pick up the cup", "ComputePathToPose"])
    np.testing.assert_allclose(t[:, : word.dim], word.embed_text(["pick up the cup",
                                                                  "ComputePathToPose"]),
                               atol=1e-7)
    assert np.all(t[:, word.dim:] == 0)


# -- node semantics -----------------------------------------------------------------------

CHILD_SETS = [
    (act("ComputePathToPose"), act("FollowPath"), act("BackUp")),
    (act("PickKnife"), act("CutCucumber")),
    (cond("IsBatteryLow"), act("NavigateToDock"), act("ChargeBattery"), act("Wait")),
]


@pytest.mark.parametrize("children", CHILD_SETS, ids=["nav", "cook", "dock"])
def test_sequence_fallback_parallel_differ(typed, word, children):
    s = vec(typed, node(Kind.SEQUENCE, "Sequence", *children))
    f = vec(typed, node(Kind.FALLBACK, "Fallback", *children))
    p = vec(typed, node(Kind.PARALLEL, "Parallel", *children))
    for a, b in ((s, f), (s, p), (f, p)):
        assert angular_similarity(a, b) < 0.95
    # The word method cannot tell them apart at all.
    ws = vec(word, node(Kind.SEQUENCE, "Sequence", *children))
    wf = vec(word, node(Kind.FALLBACK, "Fallback", *children))
    assert angular_similarity(ws, wf) == pytest.approx(1.0, abs=1e-6)


def test_fallback_family_and_sequence_family(typed):
    kids = CHILD_SETS[0]
    fb = vec(typed, node(Kind.FALLBACK, "Fallback", *kids))
    recovery = vec(typed, node(Kind.FALLBACK, "RecoveryNode", *kids))
    np.testing.assert_allclose(recovery, fb, atol=1e-7)  # one role per kind
    plain = vec(typed, node(Kind.SEQUENCE, "Sequence", *kids))
    reactive = vec(typed, node(Kind.SEQUENCE, "ReactiveSequence", *kids))
    np.testing.assert_allclose(reactive, plain, atol=1e-7)  # sequences have no role
    other = vec(typed, node(Kind.CONTROL, "IfThenElse", *kids))
    assert angular_similarity(other, fb) < 0.95 and angular_similarity(other, plain) < 0.95


def test_inverter_changes_the_vector(typed):
    for child in (act("IsStuck"), seq(act("PickCup"), act("FillWater"))):
        plain, inverted = vec(typed, child), vec(typed, deco("Inverter", child))
        assert angular_similarity(plain, inverted) < 0.95
        d = typed.word_dim
        assert np.linalg.norm(plain[:d] - inverted[:d]) == pytest.approx(0, abs=1e-6)


def test_decorator_families_differ(typed):
    child = seq(act("ComputePathToPose"), act("FollowPath"))
    ids = ["Inverter", "RetryUntilSuccessful", "Repeat", "Timeout", "ForceSuccess", "RunOnce"]
    vecs = {i: vec(typed, deco(i, child)) for i in ids}
    plain = vec(typed, child)
    for i in ids:
        assert angular_similarity(vecs[i], plain) < 0.95
    for a in ids:
        for b in ids:
            if a < b:
                assert angular_similarity(vecs[a], vecs[b]) < 0.99, (a, b)
    # Same family, same contribution: the v3 spelling, and a rate controller is timing.
    np.testing.assert_allclose(vec(typed, deco("RetryUntilSuccesful", child)),
                               vecs["RetryUntilSuccessful"], atol=1e-7)
    np.testing.assert_allclose(vec(typed, deco("RateController", child)), vecs["Timeout"],
                               atol=1e-7)


def test_decorator_family_rule():
    assert decorator_family("RetryUntilSuccesful") == "retry"
    assert decorator_family("KeepRunningUntilFailure") == "repeat"
    assert decorator_family("SpeedController") == "timing"
    assert decorator_family("MyRetryWrapper") == "retry"  # keyword of a custom ID
    assert decorator_family("LoopForever") == "repeat"
    assert decorator_family("GoalUpdater") == "decorator"
    assert role_of(deco("Frobnicate", act("X"))) == ROLE_INDEX["decorator"]
    assert role_of(seq(act("X"))) is None and role_of(act("X")) is None


def test_conditions_contribute_and_differ_from_actions(typed):
    a, c = vec(typed, act("IsBatteryLow")), vec(typed, cond("IsBatteryLow"))
    assert angular_similarity(a, c) < 0.95
    d = typed.word_dim
    np.testing.assert_allclose(a[:d], c[:d], atol=1e-7)  # same words, same paper block
    without = vec(typed, seq(act("ChargeBattery")))
    with_cond = vec(typed, seq(cond("IsBatteryLow"), act("ChargeBattery")))
    assert angular_similarity(without, with_cond) < 0.95


def test_markers_record_roles_over_unknown_words(typed, typed_markers):
    kids = (act("Qqzxv"), act("Xxqzv"))
    s, f = (node(Kind.SEQUENCE, "Sequence", *kids), node(Kind.FALLBACK, "Fallback", *kids))
    assert np.all(vec(typed, f) == 0)  # no known word, no marker: nothing to rotate
    vs, vf = vec(typed_markers, s), vec(typed_markers, f)
    assert np.all(vs == 0) and np.linalg.norm(vf) > 0
    assert typed_markers.embed([f]).empty == [True]


# -- an independent reference --------------------------------------------------------------


def rotation(theta_row: np.ndarray, d: int) -> np.ndarray:
    """The d x d matrix turning plane (2b, 2b+1) by theta_row[b]."""
    r = np.eye(d)
    for b, a in enumerate(theta_row):
        c, s = math.cos(a), math.sin(a)
        r[2 * b : 2 * b + 2, 2 * b : 2 * b + 2] = [[c, -s], [s, c]]
    return r


def reference(method: TypedMethod, n: Node, word: WordMethod) -> tuple[np.ndarray, np.ndarray]:
    """(paper vector a, rotated sum b) of a node, recursively, with explicit matrices."""
    theta, markers = method.tables()
    d = word.dim
    role = role_of(n)
    if n.kind in (Kind.ACTION, Kind.CONDITION) or (n.kind is Kind.SUBTREE and not n.children):
        v = word.phrase_vector(method.rule.words(n))
        if role is None:
            return v, v
        return v, rotation(theta[role], d) @ v + markers[role]
    a = np.zeros(d)
    b = np.zeros(d)
    if n.children:
        if n.kind in (Kind.DECORATOR, Kind.SUBTREE):
            a, b = reference(method, n.children[0], word)
        else:
            m = len(n.children)
            for i, child in enumerate(n.children):
                ca, cb = reference(method, child, word)
                a = a + math.exp(-i / method.decay) / m * ca
                b = b + math.exp(-i / method.decay) / m * cb
    if role is not None:
        b = rotation(theta[role], d) @ b + markers[role]
    return a, b


@pytest.mark.parametrize("which", ["typed", "typed_markers"])
def test_batch_equals_recursive_reference(which, word, request):
    method = request.getfixturevalue(which)
    rng = random.Random(5)
    trees = [random_tree(rng) for _ in range(40)]
    got = method.embed(trees).vectors
    for n, row in zip(trees, got, strict=True):
        a, b = reference(method, n, word)
        expected = np.concatenate([a, method.strength * (b - a)])
        np.testing.assert_allclose(row, expected, atol=1e-6)
    singles = np.vstack([method.embed([t]).vectors[0] for t in trees[:8]])
    np.testing.assert_allclose(singles, got[:8], atol=1e-7)


# -- transfer -----------------------------------------------------------------------------


def cosine(u: np.ndarray, v: np.ndarray) -> float:
    return float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))


@pytest.mark.parametrize("which", ["typed", "typed_markers"])
def test_exact_transfer_on_heterogeneous_trees(which, request):
    method = request.getfixturevalue(which)
    rng = random.Random(3)
    checked = not_scalar = 0
    while checked < 40:
        src = Tree("src", random_tree(rng))
        paths = [p for p, _ in src.walk() if p]
        if not paths:
            continue
        path = rng.choice(paths)
        new = random_tree(rng)
        replaced = src.replace(path, new)
        h_src, h_old, h_new, h_rep = method.embed(
            [src, src.node_at(path), new, replaced]).vectors.astype(np.float64)
        f = method.path_map(src, path)
        estimate = h_src - f @ h_old + f @ h_new
        if np.linalg.norm(h_rep) < 1e-9:
            continue
        assert cosine(estimate, h_rep) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(estimate, h_rep, atol=1e-5)
        np.testing.assert_allclose(method.to_context(src, path, h_old), f @ h_old, atol=1e-12)
        if method.path_is_scalar(src, path):
            w = method.path_weight(src, path)
            np.testing.assert_allclose(f, w * np.eye(method.dim), atol=1e-12)
        else:
            not_scalar += 1
        checked += 1
    assert not_scalar >= 10  # the rotated factor was really exercised


def test_scalar_factor_is_exact_under_sequences_only_and_not_otherwise(typed):
    inner = seq(act("FillWater"), cond("IsFull"))
    new = node(Kind.FALLBACK, "Fallback", act("GraspKnife"), act("SliceOnion"))
    for top, scalar in ((seq(act("PickCup"), inner, act("Serve")), True),
                        (node(Kind.FALLBACK, "Fallback", act("PickCup"), inner), False)):
        src = Tree("src", top)
        assert typed.path_is_scalar(src, "1") is scalar
        h_src, h_old, h_new, h_rep = typed.embed(
            [src, inner, new, src.replace("1", new)]).vectors.astype(np.float64)
        w = typed.path_weight(src, "1")
        assert w == pytest.approx(math.exp(-1 / 5) / len(top.children))
        estimate = h_src - w * h_old + w * h_new
        if scalar:
            assert cosine(estimate, h_rep) == pytest.approx(1.0, abs=1e-6)
        else:
            assert cosine(estimate, h_rep) < 1 - 1e-4


# -- identity and speed -------------------------------------------------------------------


def test_identity_records_the_word_model_and_the_parameters(word):
    wv = word._wv()
    base = TypedMethod(vectors=wv).identity
    assert base.name == f"typed:{wv.identity.name}" and base.dim == 2 * wv.dim
    assert base.checksum != wv.identity.checksum
    assert TypedMethod(vectors=wv).identity == base  # deterministic
    for change in ({"angle": 1.0}, {"strength": 0.5}, {"marker": 0.1}, {"seed": 1},
                   {"decay": 4.0}):
        assert TypedMethod(vectors=wv, **change).identity.checksum != base.checksum, change
    assert typed_vectors_equal_across_instances(wv)


def typed_vectors_equal_across_instances(wv) -> bool:
    tree = node(Kind.FALLBACK, "Fallback", deco("Inverter", cond("IsStuck")), act("BackUp"))
    return bool(np.array_equal(TypedMethod(vectors=wv).embed([tree]).vectors,
                               TypedMethod(vectors=wv).embed([tree]).vectors))


def test_batch_speed_is_like_the_word_methods(word, typed):
    rng = random.Random(9)
    trees = [random_tree(rng) for _ in range(3000)]
    word.embed(trees[:10])
    typed.embed(trees[:10])
    t0 = time.perf_counter()
    word.embed(trees)
    t_word = time.perf_counter() - t0
    t0 = time.perf_counter()
    typed.embed(trees)
    t_typed = time.perf_counter() - t0
    assert t_typed < 4 * t_word + 0.5, (t_typed, t_word)


# -- the real corpora ---------------------------------------------------------------------


def test_real_sequence_only_trees_keep_the_paper_vector(word, typed):
    folder = CORPORA / "ghzouli-btcpp"
    if not folder.is_dir():
        pytest.skip(f"real corpora absent: {CORPORA}")
    from taskkb.errors import TaskKBError
    from taskkb.formats import read_file

    plain, other = [], []
    for path in sorted(folder.glob("*.xml")):
        try:
            trees = read_file(path).trees
        except TaskKBError:
            continue
        for t in trees:
            kinds = {n.kind for _, n in t.walk()}
            (plain if kinds <= {Kind.SEQUENCE, Kind.ACTION} else other).append(t)
    assert len(plain) > 50 and len(other) > 100
    d = word.dim
    t_plain = typed.embed(plain).vectors
    np.testing.assert_allclose(t_plain[:, :d], word.embed(plain).vectors, atol=1e-7)
    assert np.all(t_plain[:, d:] == 0)
    t_other = typed.embed(other).vectors
    np.testing.assert_allclose(t_other[:, :d], word.embed(other).vectors, atol=1e-7)
    # Heterogeneous trees do get a structure block.
    assert np.mean(np.linalg.norm(t_other[:, d:], axis=1) > 0) > 0.9
