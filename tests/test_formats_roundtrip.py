"""Read -> write -> read gives the same trees (content hash), in XML and JSON; and the XML the
writer produces loads and ticks in BehaviorTree.CPP v4 itself (behaviortreepy).

BehaviorTree.CPP validates the ports of every node against its registered manifest, and
nodes registered from Python declare no ports; custom nodes that carry ports are therefore
loaded a second time with those ports removed, and counted apart. Every refusal by
BehaviorTree.CPP is matched to a reason that is checked against the tree itself (the port is
really in the tree, the value really is not a number, ...); an unexplained refusal fails.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import behaviortreepy as bt
import pytest

from taskkb import catalog
from taskkb.errors import FormatError
from taskkb.formats import read_file, read_text, write_json, write_xml
from taskkb.formats.btcpp_writer import canonicalize
from taskkb.tree import Kind, Node, Tree

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"
A, C, SEQ, FB, PAR, CTL, DEC, SUB = (
    Kind.ACTION, Kind.CONDITION, Kind.SEQUENCE, Kind.FALLBACK, Kind.PARALLEL, Kind.CONTROL,
    Kind.DECORATOR, Kind.SUBTREE,
)
# Built-ins the catalog lists that BehaviorTree.CPP 4.8.2 (behaviortreepy 0.1.4) lacks.
NOT_IN_BTCPP = frozenset({"TryCatch"})

FIXTURES: dict[str, str] = {
    "door_v3_explicit": """<root main_tree_to_execute="Door">
      <BehaviorTree ID="Door">
        <Fallback name="root">
          <Sequence>
            <Condition ID="IsDoorOpen"/>
            <Action ID="PassThroughDoor"/>
          </Sequence>
          <Decorator ID="RetryUntilSuccesful" num_attempts="3"><Action ID="OpenDoor"/></Decorator>
          <SequenceStar><Action ID="Smash"/></SequenceStar>
        </Fallback>
      </BehaviorTree></root>""",
    "subtrees_v4": """<root BTCPP_format="4" main_tree_to_execute="Main">
      <BehaviorTree ID="Main">
        <Sequence>
          <SubTree ID="Grab" name="first" target="{obj}"/>
          <Inverter><CheckFree/></Inverter>
          <SubTree ID="Grab" _autoremap="true"/>
          <Repeat num_cycles="2"><Wave/></Repeat>
        </Sequence>
      </BehaviorTree>
      <BehaviorTree ID="Grab">
        <ReactiveSequence><SeeObject/><Close/></ReactiveSequence>
      </BehaviorTree>
      <TreeNodesModel><Condition ID="SeeObject"/><Condition ID="CheckFree"/></TreeNodesModel>
    </root>""",
    "custom_decorator_and_builtins": """<root BTCPP_format="4">
      <BehaviorTree ID="T">
        <Fallback>
          <MyGuard><Sequence><Step1/><Step2/></Sequence></MyGuard>
          <Timeout msec="100"><Step3/></Timeout>
          <Parallel success_count="1" failure_count="1"><Step4/><Step5/></Parallel>
          <AlwaysSuccess/>
        </Fallback>
      </BehaviorTree>
      <TreeNodesModel><Decorator ID="MyGuard"/></TreeNodesModel>
    </root>""",
    "nav2_like": """<root BTCPP_format="4" main_tree_to_execute="MainTree">
      <BehaviorTree ID="MainTree">
        <RecoveryNode number_of_retries="6" name="NavigateRecovery">
          <PipelineSequence name="NavigateWithReplanning">
            <RateController hz="1.0"><ComputePathToPose goal="{goal}"/></RateController>
            <FollowPath path="{path}"/>
          </PipelineSequence>
          <ReactiveFallback name="RecoveryFallback"><GoalUpdated/><Wait wait_duration="5"/>
          </ReactiveFallback>
        </RecoveryNode>
      </BehaviorTree>
    </root>""",
}

# Leaf callbacks returned per fixture tick (all leaves succeed): the ticked leaf order.
EXPECTED_TICKS = {
    "door_v3_explicit": (["IsDoorOpen", "PassThroughDoor"], bt.NodeStatus.SUCCESS),
    "subtrees_v4": (["SeeObject", "Close", "CheckFree"], bt.NodeStatus.FAILURE),
    "custom_decorator_and_builtins": (["Step1", "Step2"], bt.NodeStatus.SUCCESS),
}


def fixture_doc(name: str) -> Tree:
    doc = read_text(FIXTURES[name], source=f"{name}.xml")
    assert doc.main is not None
    return doc.main


def edge_trees() -> list[Tree]:
    """Trees the writer must carry although no compact form can."""
    odd = Node(SEQ, "Sequence", "odd", children=(
        Node(A, "Move Base", ports={"goal": 'a "quoted" <value> & more'}),  # not an XML name
        Node(A, "Action"),                      # collides with an explicit-form tag
        Node(C, "AlwaysSuccess"),               # a built-in ID used as a condition
        Node(A, "Both"), Node(C, "Both"),       # one ID, two kinds
        Node(A, "Gripper", "ünïcødé", {"multi": "line1\nline2\tend"}),
        Node(CTL, "Inverter", children=(Node(A, "x"),)),  # <Control ID="Inverter">
        Node(CTL, "MyParallel", children=(Node(A, "y"), Node(A, "z"))),
        Node(SUB, "Unlinked", ports={"p": "{q}"}),
        Node(SUB, "Linked", children=(Node(FB, "Fallback", children=(
            Node(SUB, "Inner", children=(Node(C, "Deep"),)), Node(A, "Linked"))),)),
    ))
    return [Tree("Edge", odd), Tree("Leaf", Node(A, "Leaf"))]


def roundtrip_xml(trees: list[Tree], **kw: object) -> dict[str, Tree]:
    text = write_xml(trees, **kw)  # type: ignore[arg-type]
    doc = read_text(text, source="written.xml", fmt="xml")
    return {t.id: t for t in doc.trees}


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_fixture_roundtrip_xml_and_json(name: str) -> None:
    doc = read_text(FIXTURES[name], source=f"{name}.xml")
    back = roundtrip_xml(list(doc.trees), main=doc.main_tree_id)
    for tree in doc.trees:
        assert back[tree.id] == tree
        assert back[tree.id].content_hash == tree.content_hash
    again = read_text(write_json(list(doc.trees), main=doc.main_tree_id), fmt="json")
    assert again.trees == doc.trees and again.main_tree_id == doc.main_tree_id


def test_edge_trees_roundtrip() -> None:
    trees = edge_trees()
    text = write_xml(trees, main="Edge")
    back = roundtrip_xml(trees, main="Edge")
    assert back["Edge"].content_hash == trees[0].content_hash
    assert back["Leaf"] == trees[1]
    assert back["Linked"].root.children[1] == Node(A, "Linked")  # an action named as a tree
    assert '<Action ID="Move Base"' in text and '<Control ID="Inverter">' in text
    assert '<Condition ID="AlwaysSuccess"/>' in text
    assert "<TreeNodesModel>" in text and '<Action ID="Gripper"/>' in text
    assert 'ID="Both"' not in text.split("<TreeNodesModel>")[1]  # ambiguous: explicit forms
    assert text.count('<BehaviorTree ID="Inner">') == 1


def test_json_one_tree_is_its_canonical_object() -> None:
    tree = fixture_doc("door_v3_explicit")
    text = write_json(tree)
    assert read_text(text, fmt="json").trees == (tree,)
    import json

    assert json.loads(text) == json.loads(tree.canonical_json())


def test_canonical_ids_spell_v4_and_roundtrip_to_the_canonical_tree() -> None:
    tree = fixture_doc("door_v3_explicit")
    text = write_xml(tree, canonical_ids=True)
    assert "SequenceStar" not in text and "<SequenceWithMemory>" in text
    assert "<RetryUntilSuccessful" in text
    back = read_text(text, fmt="xml").trees[0]
    assert back == canonicalize(tree) != tree


@pytest.mark.parametrize(
    ("trees", "match"),
    [
        ([Tree("T", Node(SEQ, "MySeq", children=(Node(A, "a"),)))],
         "cannot be written in BehaviorTree.CPP XML"),
        ([Tree("T", Node(A, "a", ports={"name": "x"}))], "port name 'name'"),
        ([Tree("T", Node(A, "a", ports={"bad key": "x"}))], "port name 'bad key'"),
        ([Tree("T", Node(A, "a", ports={"k": "\x01"}))], "cannot write as XML"),
        ([Tree("T", Node(SUB, "U")), Tree("U", Node(A, "a"))], "would be linked"),
        ([Tree("T", Node(A, "a")), Tree("T", Node(A, "b"))], "two different trees"),
        ([Tree("T", Node(SEQ, "Sequence", children=(
            Node(SUB, "S", children=(Node(A, "a"),)), Node(SUB, "S", children=(Node(A, "b"),)))))],
         "two different definitions"),
        ([Tree("T", Node(SEQ, "Sequence"))], "has no children"),
        ([Tree("T", Node(DEC, "Inverter"))], "has 0 children"),
        ([], "no tree to write"),
    ],
)
def test_writer_refuses_what_xml_cannot_carry(trees: list[Tree], match: str) -> None:
    with pytest.raises(FormatError, match=match):
        write_xml(trees)


def test_writer_main_must_be_written() -> None:
    with pytest.raises(FormatError, match="not among the trees"):
        write_xml([Tree("T", Node(A, "a"))], main="Other")
    two = write_xml([Tree("T", Node(A, "a")), Tree("U", Node(A, "b"))])
    assert "main_tree_to_execute" not in two
    assert read_text(two, fmt="xml").main_tree_id is None


# ----------------------------------------------------------------------------------------
# The corpora


def corpus_docs() -> Iterator[tuple[Path, Tree]]:
    if not CORPORA.is_dir():
        pytest.skip(f"corpora not found at {CORPORA}")
    for path in sorted(CORPORA.rglob("*")):
        if not path.is_file() or path.name == "README.md":
            continue
        try:
            doc = read_file(path)
        except FormatError:
            continue
        for tree in doc.trees:
            yield path, tree


@pytest.fixture(scope="module")
def corpus_trees() -> list[tuple[Path, Tree]]:
    return list(corpus_docs())


@pytest.mark.shared
def test_every_corpus_tree_roundtrips(corpus_trees: list[tuple[Path, Tree]]) -> None:
    assert len(corpus_trees) > 900
    failures = []
    for path, tree in corpus_trees:
        back = roundtrip_xml([tree])
        if back[tree.id].content_hash != tree.content_hash:
            failures.append(f"{path}: {tree.id} (XML)")
        if read_text(write_json(tree), fmt="json").trees[0].content_hash != tree.content_hash:
            failures.append(f"{path}: {tree.id} (JSON)")
        canon = canonicalize(tree)
        if roundtrip_xml([tree], canonical_ids=True)[tree.id] != canon:
            failures.append(f"{path}: {tree.id} (XML, canonical IDs)")
    assert failures == []


# ----------------------------------------------------------------------------------------
# BehaviorTree.CPP


BUDGET = 100  # leaf calls per run; then leaves answer RUNNING, which stops every loop


@dataclass
class Run:
    ticked: list[str]
    status: bt.NodeStatus | None = None

    def leaf(self, node: bt.TreeNode) -> bt.NodeStatus:
        self.ticked.append(node.name())
        return bt.NodeStatus.SUCCESS if len(self.ticked) <= BUDGET else bt.NodeStatus.RUNNING


class TickError(RuntimeError):
    """BehaviorTree.CPP loaded the tree but a tick raised."""


def custom_ids(tree: Tree) -> dict[str, Kind]:
    """IDs BehaviorTree.CPP does not know, which the test registers from Python."""
    out: dict[str, Kind] = {}
    for _, node in tree.walk():
        if node.kind is not SUB and not catalog.is_btcpp_builtin(node.id):
            out[node.id] = node.kind
    return out


def why_not_loadable(tree: Tree) -> str | None:
    for _, node in tree.walk():
        if node.kind is SUB and not node.children:
            return "unresolved sub-tree"
        if node.id in NOT_IN_BTCPP:
            return f"{node.id} is absent from behaviortreepy's BehaviorTree.CPP"
        if node.kind.is_composite and not catalog.is_btcpp_builtin(node.id):
            return "custom control node (not registrable from Python)"
    return None


def strip_custom_ports(tree: Tree) -> Tree:
    custom = custom_ids(tree)

    def fix(node: Node) -> Node:
        kids = tuple(fix(c) for c in node.children)
        ports = () if node.id in custom and node.kind is not SUB else node.ports
        return Node(node.kind, node.id, node.name, ports, kids)

    return Tree(tree.id, fix(tree.root))


def load_and_tick(tree: Tree) -> Run:
    """Write ``tree``, load it in BehaviorTree.CPP with every custom ID registered, tick it."""
    run = Run([])
    factory = bt.BehaviorTreeFactory()
    for node_id, kind in custom_ids(tree).items():
        if kind is A:
            factory.register_simple_action(node_id, run.leaf)
        elif kind is C:
            factory.register_simple_condition(node_id, run.leaf)
        elif kind is DEC:
            factory.register_simple_decorator(node_id, lambda status, node: status)
    loaded = factory.create_tree_from_text(write_xml(tree, canonical_ids=True))
    for _ in range(5):
        try:
            run.status = loaded.tick_once()
        except RuntimeError as exc:
            if "MUST never return RUNNING" not in str(exc):
                raise TickError(str(exc)) from None
            run.status = bt.NodeStatus.RUNNING  # the budget stopped a looping tree
        if run.status is not bt.NodeStatus.RUNNING:
            break
    return run


def explain(tree: Tree, message: str, at_tick: bool = False) -> str | None:
    """A reason, checked against the tree, for a refusal by BehaviorTree.CPP; else None."""
    nodes = [n for _, n in canonicalize(tree).walk()]
    m = re.search(r"port with name \[(\w+)\] is found in the XML \(<(\w+)>", message)
    if m:
        port, tag = m.groups()  # the tag: the node's ID, or Action/Condition/... if explicit
        owners = [n for n in nodes if n.port(port) is not None
                  and (n.id == tag or tag in catalog.EXPLICIT_TAGS)]
        if owners:
            node_id = owners[0].id
            return "port unknown to the node's manifest" + (
                " (custom node: Python declares no ports)"
                if not catalog.is_btcpp_builtin(node_id) else f" (built-in {node_id})")
    m = re.search(r"Missing parameter \[(\w+)\]", message)
    if m and at_tick and any((n.port(m.group(1)) or "").startswith("{") for n in nodes):
        return f"port {m.group(1)} reads a blackboard entry that nothing set"
    if m and any(catalog.is_btcpp_builtin(n.id) and n.port(m.group(1)) is None for n in nodes):
        return f"built-in lacks required port {m.group(1)}"
    m = re.search(r'port with name "(\w+)" and value "([^"]*)" can not be converted', message)
    if m and any(n.port(m.group(1)) == m.group(2) for n in nodes):
        return "built-in port value is not a number"
    if "must not use the name of a registered" in message:
        ids = {n.id for n in nodes if n.kind is SUB} | {tree.id}
        if ids & set(custom_ids(tree)):
            return "a tree ID is also a leaf ID"
    return None


@pytest.mark.parametrize("name", sorted(EXPECTED_TICKS))
def test_fixtures_load_and_tick_in_btcpp(name: str) -> None:
    tree = fixture_doc(name)
    assert why_not_loadable(tree) is None
    run = load_and_tick(tree)
    ticked, status = EXPECTED_TICKS[name]
    assert run.ticked == ticked
    assert run.status == status


def test_nav2_fixture_is_refused_for_its_custom_controls() -> None:
    assert why_not_loadable(fixture_doc("nav2_like")) == (
        "custom control node (not registrable from Python)")


@pytest.mark.shared
@pytest.mark.slow
def test_corpus_trees_load_in_btcpp(corpus_trees: list[tuple[Path, Tree]]) -> None:
    outcome: Counter[str] = Counter()
    unexplained: list[str] = []
    for path, tree in corpus_trees:
        reason = why_not_loadable(tree)
        if reason:
            outcome[f"skipped: {reason}"] += 1
            continue
        label = "loaded as written"
        candidate = tree
        for attempt in range(2):
            try:
                run = load_and_tick(candidate)
            except RuntimeError as exc:
                why = explain(candidate, str(exc), isinstance(exc, TickError))
                if why is None:
                    unexplained.append(f"{path}:{tree.id}: {str(exc).splitlines()[0]}")
                    break
                if attempt == 0 and why.endswith("(custom node: Python declares no ports)"):
                    candidate, label = strip_custom_ports(tree), "loaded with custom ports removed"
                    continue
                if isinstance(exc, TickError):
                    outcome[f"{label}; a tick raised: {why}"] += 1
                else:
                    outcome[f"refused by BehaviorTree.CPP: {why}"] += 1
                break
            outcome[label] += 1
            assert run.status in (bt.NodeStatus.SUCCESS, bt.NodeStatus.FAILURE,
                                  bt.NodeStatus.RUNNING)
            break
    print("\nBehaviorTree.CPP load of corpus trees:")
    for key, count in sorted(outcome.items()):
        print(f"  {count:5d}  {key}")
    assert unexplained == []
    exact = sum(n for key, n in outcome.items() if key.startswith("loaded as written"))
    loaded = sum(n for key, n in outcome.items() if key.startswith("loaded"))
    assert exact >= 200
    assert loaded >= 600


def _json_dumps_canonical(tree: Tree) -> str:
    import json

    return json.dumps(tree.to_dict(), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def _checked_copy(node: Node) -> Node:
    """The node rebuilt through ``Node()``, which checks and sorts what it is given."""
    return Node(node.kind, node.id, node.name, dict(node.ports),
                tuple(_checked_copy(c) for c in node.children))


@pytest.mark.shared
def test_reader_nodes_and_direct_json_agree_with_the_checked_path(
    corpus_trees: list[tuple[Path, Tree]],
) -> None:
    """The reader builds nodes without ``Node()``'s checks and writes canonical JSON without
    json.dumps: both must give exactly what the checked, generic path gives."""
    assert len(corpus_trees) > 900
    for path, tree in corpus_trees:
        copy = Tree(tree.id, _checked_copy(tree.root))
        assert copy == tree and hash(copy.root) == hash(tree.root), path
        assert tree.canonical_json() == _json_dumps_canonical(copy), path


@pytest.mark.parametrize("text", ['say "hi"\\', "é\u2028\x01\t\n", "\U0001f916 ü", "</x>&<"])
def test_direct_json_escapes_like_json(text: str) -> None:
    leaf = Node(A, text, text, {"b": text, "a": "1"})
    tree = Tree(text, Node(SEQ, "Sequence", None, {}, (leaf, Node(DEC, "Inverter", None, {},
                                                                   (leaf,)))))
    assert tree.canonical_json() == _json_dumps_canonical(tree)


def test_direct_json_falls_back_to_json_for_what_it_does_not_write() -> None:
    # Duplicate port keys collapse as dict() does; a non-string value is json's business.
    dup = Tree("t", Node(A, "Go", None, (("k", "1"), ("k", "2"))))
    assert dup.canonical_json() == _json_dumps_canonical(dup)
    odd = Tree("t", Node(A, "Go", None, (("n", 3),)))  # type: ignore[arg-type]
    assert odd.canonical_json() == _json_dumps_canonical(odd)
