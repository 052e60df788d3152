"""Differential test: taskkb.ticking.run() against BehaviorTree.CPP v4 itself (behaviortreepy).

Every tree is written as BehaviorTree.CPP v4 XML in which each scripted leaf is a
``TkAction``/``TkCondition`` whose ``name`` is ``@<path>``; their callbacks record the path and
return the scripted status. The recorded leaf order and the final status must equal what
``run()`` reports on the original tree (filtered to those leaves; built-in leaves such as
``AlwaysSuccess`` have no callback but steer the flow all the same).

Two parts: hand-written fixtures covering every BehaviorTree.CPP built-in the simulator models,
each under many outcome scenarios; and every qualifying tree of ../shared/corpora (trees whose
controls and decorators are all BehaviorTree.CPP v4 built-ins), with the trees BehaviorTree.CPP
refuses or whose flow depends on blackboard values counted by reason.
"""

from __future__ import annotations

import faulthandler
import random
import re
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import behaviortreepy as bt
import pytest

from taskkb import catalog
from taskkb.formats import FormatError, read_file, write_xml
from taskkb.ticking import run
from taskkb.tree import Kind, Node, Path, Tree, format_path

CORPORA = FsPath(__file__).resolve().parents[1].parent / "shared" / "corpora"

LEAF_IDS = {Kind.ACTION: "TkAction", Kind.CONDITION: "TkCondition"}
# Built-in leaves BehaviorTree.CPP runs itself (the simulator models them the same way).
BUILTIN_LEAVES = frozenset({"AlwaysSuccess", "AlwaysFailure", "SetBlackboard", "UnsetBlackboard",
                            "Script", "Sleep", "ScriptCondition", "WasEntryUpdated"})
# Built-ins the catalog lists that BehaviorTree.CPP 4.8.2 (behaviortreepy 0.1.4) lacks.
NOT_IN_BTCPP = frozenset({"TryCatch"})
SCRIPT_ATTRS = ("_failureIf", "_successIf", "_skipIf", "_while")
POST_ATTRS = ("_onSuccess", "_onFailure", "_post", "_onHalted")
# Ports that feed a value out of a node, not into the control flow.
OUTPUT_PORTS = frozenset({"value", "output_key"})
# Nodes that tick other children while one is RUNNING. BehaviorTree.CPP's Sleep wakes the
# tree before it clears its "waiting" flag, so how often those siblings are re-ticked while a
# Sleep runs depends on thread timing there (Delay sets its flag first: deterministic).
RETICKING = frozenset({"ReactiveSequence", "ReactiveFallback", "WhileDoElse", "Parallel",
                       "ParallelAll"})
TIMER_SLEEP_MS = 30  # between root ticks while RUNNING, for trees with timers (1 ms here)
IDLE_SLEEP_MS = 1  # for trees without: nothing can wake them up early, so keep it short
PREFIX_LEAVES = 40  # a never-ending scenario keeps its outcomes for this many leaf ticks
# Simulator budgets here: a scenario past them is handled as a never-ending one.
SIM_BUDGET = {"max_ticks": 300, "max_leaf_ticks": 3_000}


# --------------------------------------------------------------------------- preparing trees


def _is_bb(value: str) -> bool:
    v = value.strip()
    return len(v) >= 3 and v[0] == "{" and v[-1] == "}"


def _int(value: str | None) -> int | None:
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


def scripted_leaf(node: Node) -> bool:
    """A leaf BehaviorTree.CPP ticks through our callback."""
    if node.kind is Kind.SUBTREE:
        return not node.children
    return node.kind.is_leaf_kind and catalog.canonical_id(node.id) not in BUILTIN_LEAVES


def _ports_for_btcpp(node: Node) -> dict[str, str]:
    """The ports as BehaviorTree.CPP v4 takes them, with the simulator's time model."""
    cid = catalog.canonical_id(node.id)
    ports = dict(node.ports)
    if cid == "Parallel":  # v3.8 spellings
        for v3, v4 in (("success_threshold", "success_count"),
                       ("failure_threshold", "failure_count")):
            if v3 in ports and v4 not in ports:
                ports[v4] = ports.pop(v3)
    if cid == "Parallel" and "threshold" in ports and "success_count" not in ports:
        threshold = _int(ports.pop("threshold"))
        if threshold is not None:  # v3: succeed at `threshold`, fail once out of reach
            n = len(node.children)
            ports["success_count"] = str(threshold)
            ports.setdefault("failure_count", str(max(1, n - min(threshold, n) + 1)))
    if cid == "Delay" and "delay_msec" in ports:
        ports["delay_msec"] = "1"  # any delay: over by the next root tick
    if cid == "Sleep" and (_int(ports.get("msec")) or 0) > 0:
        ports["msec"] = "1"
    if cid == "Timeout":
        ports["msec"] = "3600000"  # never fires
    return ports


def prepare(tree: Tree) -> Tree:
    """The tree as fed to BehaviorTree.CPP: scripted leaves renamed, v4 IDs, one sub-tree
    definition per reference (so each leaf occurrence has its own name)."""

    def fix(node: Node, path: Path) -> Node:
        if scripted_leaf(node):
            kind = node.kind if node.kind.is_leaf_kind else Kind.ACTION
            keep = {k: v for k, v in node.ports if k in SCRIPT_ATTRS + POST_ATTRS}
            return Node(kind, LEAF_IDS[kind], "@" + format_path(path), keep)
        kids = tuple(fix(c, (*path, i)) for i, c in enumerate(node.children))
        if node.kind is Kind.SUBTREE:
            unique = f"{node.id}__{format_path(path).replace('/', '_') or 'top'}"
            return Node(Kind.SUBTREE, unique, None, (), kids)
        return Node(node.kind, catalog.canonical_id(node.id), None, _ports_for_btcpp(node), kids)

    return Tree(tree.id, fix(tree.root, ()))


def exclusion(tree: Tree) -> str | None:
    """Why BehaviorTree.CPP cannot be compared on this tree, or ``None``."""
    for _, node in tree.walk():
        cid = catalog.canonical_id(node.id)
        if node.kind is Kind.SUBTREE:
            continue
        if not node.kind.is_leaf_kind and not catalog.is_btcpp_builtin(node.id):
            return "non-built-in control or decorator"
        if cid in NOT_IN_BTCPP:
            return "not registered by BehaviorTree.CPP 4.8.2"
    for path, node in tree.walk():
        timed = catalog.canonical_id(node.id) == "Sleep" and node.port("msec") != "0"
        if timed and any(
            catalog.canonical_id(tree.node_at(path[:i]).id) in RETICKING for i in range(len(path))
        ):
            return "timing-dependent: Sleep under a node that re-ticks its siblings"
    for _, node in tree.walk():
        cid = catalog.canonical_id(node.id)
        if cid in ("SkipUnlessUpdated", "WaitValueUpdate", "WasEntryUpdated"):
            return "blackboard-dependent: entry-update node"
        for key, value in node.ports:
            if key in SCRIPT_ATTRS and value.strip() not in ("true", "false"):
                return "blackboard-dependent: script pre-condition"
        if node.kind is Kind.SUBTREE or scripted_leaf(node):
            continue
        if cid == "Precondition" and (node.port("if") or "").strip() not in ("true", "false"):
            return "blackboard-dependent: Precondition script"
        if cid == "ScriptCondition" and (node.port("code") or "").strip() not in (
            "true", "false"
        ):
            return "blackboard-dependent: ScriptCondition script"
        for key, value in node.ports:
            if key not in OUTPUT_PORTS and _is_bb(value):
                return "blackboard-dependent: port read from the blackboard"
    return None


# --------------------------------------------------------------------------- running BT.CPP


@dataclass
class Harness:
    """One factory whose two leaf IDs replay scripted outcomes and record the leaf order."""

    log: list[str] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)
    outcomes: Mapping[str, Sequence[bool]] = field(default_factory=dict)
    limit: int = 0
    overflow: bool = False

    def __post_init__(self) -> None:
        self.factory = bt.BehaviorTreeFactory()
        self.factory.register_simple_action("TkAction", self._tick)
        self.factory.register_simple_condition("TkCondition", self._tick)

    def _tick(self, node: bt.TreeNode) -> bt.NodeStatus:
        path = node.name()[1:]
        self.log.append(path)
        if len(self.log) > self.limit:  # ends any loop a failure ends; reported as overflow
            self.overflow = True
            return bt.NodeStatus.FAILURE
        values = self.outcomes.get(path, (True,))
        value = values[min(self.counts[path], len(values) - 1)]
        self.counts[path] += 1
        return bt.NodeStatus.SUCCESS if value else bt.NodeStatus.FAILURE

    def run(
        self, xml: str, outcomes: Mapping[str, Sequence[bool]], *, limit: int, sleep_ms: int,
        max_root_ticks: int | None = None,
    ) -> tuple[str, list[str]]:
        """Build and run the tree; the final status name and the leaf paths in order.

        ``max_root_ticks=None`` uses ``tick_while_running()`` itself; otherwise the same
        loop, bounded: ``tick_once()`` (a
        tick plus the re-ticks a wake-up signal asks for) and, while RUNNING, ``sleep()``
        (which a wake-up interrupts) -- exactly what ``tickWhileRunning`` does.
        """
        self.log, self.counts, self.outcomes = [], Counter(), outcomes
        self.limit, self.overflow = limit, False
        tree = self.factory.create_tree_from_text(xml)
        if max_root_ticks is None:
            status = tree.tick_while_running(sleep_ms)
        else:
            status = tree.tick_once()
            rounds = 1
            while status == bt.NodeStatus.RUNNING and rounds < max_root_ticks:
                tree.sleep(sleep_ms)
                status = tree.tick_once()
                rounds += 1
            if status == bt.NodeStatus.RUNNING:
                tree.halt_tree()
                self.overflow = True
        return status.name, list(self.log)


def scenarios(paths: Sequence[str], seed: int) -> Iterator[dict[str, tuple[bool, ...]]]:
    """All succeed, all fail, each leaf failing alone (at most 10, spread), and random
    per-tick sequences."""
    yield {}
    yield {p: (False,) for p in paths}
    if len(paths) <= 10:
        picks = list(paths)
    else:
        picks = [paths[round(i * (len(paths) - 1) / 9)] for i in range(10)]
    for p in picks:
        yield {p: (False,)}
    if len(paths) > 1:
        yield {p: (i % 2 == 1,) for i, p in enumerate(paths)}
    rng = random.Random(seed)
    for _ in range(3):
        yield {p: tuple(rng.random() < 0.7 for _ in range(rng.randint(1, 3))) for p in paths}


def leaf_paths(tree: Tree) -> list[str]:
    return [format_path(p) for p, n in tree.walk() if scripted_leaf(n)]


@dataclass
class Outcome:
    compared: int = 0  # scenarios compared to the end
    patched: int = 0  # of which: never-ending scenarios made to end (see compare())
    skipped: int = 0  # never-ending scenarios no leaf outcome can end
    mismatches: list[str] = field(default_factory=list)


def has_timers(tree: Tree) -> bool:
    return any(catalog.canonical_id(n.id) in ("Delay", "Sleep") for _, n in tree.walk())


def ending(
    tree: Tree, outcomes: dict[str, tuple[bool, ...]], scripted: set[str]
) -> dict[str, tuple[bool, ...]] | None:
    """A scenario that ends, for one that loops forever: the same outcomes for the first
    ``PREFIX_LEAVES`` leaf executions, then every leaf returning one value (whichever of
    false/true the simulator finds to end the run); ``None`` when neither does.

    BehaviorTree.CPP cannot be stopped from a callback (a loop such as ``Retry -1`` re-ticks
    inside one ``tick_once()``), so the never-ending scenario itself is never run there.
    """
    cut = run(tree, outcomes, max_ticks=SIM_BUDGET["max_ticks"], max_leaf_ticks=PREFIX_LEAVES)
    counts = Counter(format_path(p) for p in cut.executed)
    for last in (False, True):
        patched = {}
        for p in scripted:
            values = outcomes.get(p, (True,))
            head = tuple(values[min(i, len(values) - 1)] for i in range(counts[p]))
            patched[p] = (*head, last)
        if not run(tree, patched, **SIM_BUDGET).truncated:
            return patched
    return None


def compare(
    harness: Harness, tree: Tree, xml: str, outcomes: dict[str, tuple[bool, ...]], *,
    bounded: bool, result: Outcome,
) -> None:
    """Run one scenario in both and record the verdict (a never-ending scenario is replaced
    by :func:`ending`'s)."""
    scripted = {format_path(p) for p, n in tree.walk() if scripted_leaf(n)}
    sim = run(tree, outcomes, **SIM_BUDGET)
    if sim.truncated:
        patched = ending(tree, outcomes, scripted)
        if patched is None:
            result.skipped += 1
            return
        outcomes = patched
        result.patched += 1
        sim = run(tree, outcomes, **SIM_BUDGET)
    expected = [format_path(p) for p in sim.executed if format_path(p) in scripted]
    status, log = harness.run(
        xml, outcomes, limit=len(expected) + 50,
        sleep_ms=TIMER_SLEEP_MS if has_timers(tree) else IDLE_SLEEP_MS,
        max_root_ticks=sim.ticks + 50 if bounded else None,
    )
    result.compared += 1
    if status != sim.status.value or log != expected or harness.overflow:
        result.mismatches.append(
            f"{tree.id} outcomes={outcomes}: BT.CPP {status} {log[:40]}"
            f"{' (overflow)' if harness.overflow else ''} vs run() {sim.status.value}"
            f" {expected[:40]}"
        )


# --------------------------------------------------------------------------- fixtures


def act(name: str, **ports: str) -> Node:
    return Node(Kind.ACTION, "Act", name, ports)


def cond(name: str, **ports: str) -> Node:
    return Node(Kind.CONDITION, "Check", name, ports)


def ctl(node_id: str, *children: Node, **ports: str) -> Node:
    known = catalog.lookup(node_id)
    kind = known.kind if known else Kind.CONTROL
    if kind is Kind.DECORATOR or kind.is_leaf_kind:
        raise ValueError(node_id)
    return Node(kind, node_id, None, ports, children)


def dec(node_id: str, child: Node, **ports: str) -> Node:
    return Node(Kind.DECORATOR, node_id, None, ports, (child,))


def builtin(node_id: str, **ports: str) -> Node:
    return Node(catalog.lookup(node_id).kind, node_id, None, ports)  # type: ignore[union-attr]


def subtree(tree_id: str, body: Node | None) -> Node:
    return Node(Kind.SUBTREE, tree_id, None, (), (body,) if body is not None else ())


def deep_chain(levels: int) -> Node:
    """Sequences, fallbacks and decorators nested ``levels`` deep with a leaf at each level."""
    node: Node = act("bottom")
    for i in range(levels):
        match i % 4:
            case 0:
                node = ctl("Sequence", act(f"s{i}"), node)
            case 1:
                node = dec("ForceSuccess", node)
            case 2:
                node = ctl("Fallback", node, act(f"f{i}"))
            case _:
                node = ctl("ReactiveSequence", cond(f"c{i}"), node)
    return node


def _fixtures() -> dict[str, Node]:
    a, b, c, d, e = (act(x) for x in "abcde")
    k = cond("k")
    body = ctl("Sequence", act("in1"), act("in2"))
    return {
        "sequence": ctl("Sequence", a, b, c),
        "sequence_with_memory": ctl("SequenceWithMemory", a, b, c),
        "sequence_star_v3": ctl("SequenceStar", a, b),
        "reactive_sequence": ctl("ReactiveSequence", k, a, b),
        "fallback": ctl("Fallback", a, b, c),
        "reactive_fallback": ctl("ReactiveFallback", k, a, b),
        "reactive_over_memory": ctl("ReactiveSequence", k, ctl("SequenceWithMemory", a, b, c)),
        "reactive_fallback_over_memory": ctl(
            "ReactiveFallback", k, ctl("SequenceWithMemory", a, b)
        ),
        "parallel_default": ctl("Parallel", a, b, c),
        "parallel_counts": ctl("Parallel", a, b, c, success_count="2", failure_count="2"),
        "parallel_negative": ctl("Parallel", a, b, c, success_count="-2", failure_count="-1"),
        "parallel_v38_thresholds": ctl(
            "Parallel", a, b, c, success_threshold="2", failure_threshold="2"
        ),
        "parallel_v3_threshold": ctl("Parallel", a, b, c, threshold="2"),
        "parallel_running_children": ctl(
            "Parallel", ctl("ReactiveSequence", k, ctl("SequenceWithMemory", a, b)),
            ctl("SequenceWithMemory", c, d), e, success_count="2",
        ),
        "parallel_all": ctl("ParallelAll", a, b, c),
        "parallel_all_max2": ctl(
            "ParallelAll", a, ctl("SequenceWithMemory", b, c), d, max_failures="2"
        ),
        "if_then": ctl("IfThenElse", k, a),
        "if_then_else": ctl("IfThenElse", k, ctl("SequenceWithMemory", a, b), c),
        "while_do": ctl("WhileDoElse", k, a),
        "while_do_else": ctl("WhileDoElse", k, ctl("SequenceWithMemory", a, b), c),
        "inverter": ctl("Sequence", dec("Inverter", k), a, dec("Inverter", b)),
        "force": ctl("Fallback", dec("ForceFailure", a), dec("ForceSuccess", b), c),
        "repeat": dec("Repeat", ctl("Sequence", a, b), num_cycles="3"),
        "repeat_memory": dec("Repeat", ctl("SequenceWithMemory", a, b), num_cycles="2"),
        "repeat_forever": dec("Repeat", ctl("Sequence", a, b), num_cycles="-1"),
        "repeat_reactive": ctl(
            "ReactiveSequence", k, dec("Repeat", ctl("Fallback", a, b), num_cycles="3")
        ),
        "retry": dec("RetryUntilSuccessful", ctl("Sequence", a, b), num_attempts="3"),
        "retry_v3": dec("RetryUntilSuccesful", a, num_attempts="2"),
        "retry_forever": dec("RetryUntilSuccessful", a, num_attempts="-1"),
        "retry_memory": dec(
            "RetryUntilSuccessful", ctl("SequenceWithMemory", a, b, c), num_attempts="3"
        ),
        "retry_halted_memory": dec("RetryUntilSuccessful", ctl(
            "ReactiveSequence", k, ctl("SequenceWithMemory", a, b, c)), num_attempts="3"),
        "keep_running": dec("KeepRunningUntilFailure", ctl("Sequence", a, b)),
        "keep_running_reactive": ctl(
            "ReactiveFallback", k, dec("KeepRunningUntilFailure", a)
        ),
        "run_once": dec("Repeat", ctl("Sequence", dec("RunOnce", a), b), num_cycles="3"),
        "run_once_no_skip": dec(
            "Repeat", ctl("Sequence", dec("RunOnce", a, then_skip="false"), b), num_cycles="3"
        ),
        "delay": ctl("ReactiveSequence", k, dec("Delay", a, delay_msec="10"), b),
        "delay_in_sequence": ctl("Sequence", a, dec("Delay", b, delay_msec="5"), c),
        "timeout": dec("Timeout", ctl("Sequence", a, b), msec="1000"),
        "precondition": ctl(
            "Sequence",
            dec("Precondition", a, **{"if": "true"}),
            dec("Precondition", b, **{"if": "false", "else": "SKIPPED"}),
            dec("Precondition", c, **{"if": "false", "else": "SUCCESS"}),
            d,
        ),
        "precondition_fails": ctl(
            "Fallback", dec("Precondition", a, **{"if": "false"}), b
        ),
        "all_skipped": ctl(
            "Sequence", dec("Precondition", a, **{"if": "false", "else": "SKIPPED"})
        ),
        "always": ctl(
            "Fallback", builtin("AlwaysFailure"), ctl("Sequence", builtin("AlwaysSuccess"), a)
        ),
        "blackboard_and_script": ctl(
            "Sequence", builtin("SetBlackboard", value="1", output_key="k1"),
            builtin("Script", code="x := 1"), a,
        ),
        "script_condition": ctl("Fallback", builtin("ScriptCondition", code="false"), a),
        "subtree_twice": ctl("Sequence", subtree("Body", body), a, subtree("Body", body)),
        "subtree_unresolved": ctl("Sequence", a, subtree("Missing", None), b),
        "async_sequence": ctl("ReactiveSequence", k, ctl("AsyncSequence", a, b, c)),
        "async_fallback": ctl("ReactiveSequence", k, ctl("AsyncFallback", a, b)),
        "switch": ctl("Switch2", a, b, c, variable="2", case_1="1", case_2="2"),
        "switch_default": ctl("Switch3", a, b, c, d, variable="x", case_1="1", case_2="2",
                              case_3="3"),
        "loop": ctl("ReactiveSequence", k, dec("LoopInt", a, queue="1;2;3")),
        "sleep": ctl("Sequence", k, ctl("Sequence", builtin("Sleep", msec="20"), a)),
        "script_preconditions": ctl(
            "Sequence", act("a", _skipIf="true"), act("b", _failureIf="false"), c
        ),
        "script_success_if": ctl("Fallback", act("a", _successIf="true"), b),
        "script_while_false": ctl("Sequence", act("a", _while="false"), b),
        "mixed": ctl(
            "Fallback",
            ctl("Sequence", k, dec("Repeat", ctl("SequenceWithMemory", a, b), num_cycles="2")),
            ctl("ReactiveFallback", cond("k2"), dec(
                "RetryUntilSuccessful", ctl("Sequence", c, dec("Inverter", d)), num_attempts="2"
            )),
            ctl("Parallel", e, act("f"), success_count="1"),
        ),
        "deep": deep_chain(120),
    }


FIXTURES = _fixtures()


@pytest.fixture
def watchdog(request: pytest.FixtureRequest) -> Iterator[None]:
    """Kill the run with a traceback rather than hang, should BehaviorTree.CPP loop where
    the simulator says the tree ends (a loop re-ticking inside one tick cannot be stopped
    from Python)."""
    marker = request.node.get_closest_marker("slow")
    faulthandler.dump_traceback_later(600 if marker else 60, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def test_fixtures_cover_every_builtin_the_simulator_models() -> None:
    used = {catalog.canonical_id(n.id) for root in FIXTURES.values() for _, n in root.walk()}
    wanted = {
        "Sequence", "SequenceWithMemory", "ReactiveSequence", "AsyncSequence", "Fallback",
        "ReactiveFallback", "AsyncFallback", "Parallel", "ParallelAll", "IfThenElse",
        "WhileDoElse", "Switch2", "Switch3", "Inverter", "ForceSuccess", "ForceFailure",
        "Repeat", "RetryUntilSuccessful", "KeepRunningUntilFailure", "RunOnce", "Delay",
        "Timeout", "Precondition", "LoopInt", "AlwaysSuccess", "AlwaysFailure",
        "SetBlackboard", "Script", "ScriptCondition", "Sleep",
    }
    assert wanted <= used, wanted - used


@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_fixture_matches_btcpp(label: str, watchdog: None) -> None:
    tree = Tree("Main", FIXTURES[label])
    assert exclusion(tree) is None
    xml = write_xml(prepare(tree))
    harness = Harness()
    result = Outcome()
    paths = leaf_paths(tree)
    seed = int(tree.content_hash[:8], 16)
    extra = [{p: (True, True, False) for p in paths}, {p: (False, False, True) for p in paths}]
    for outcomes in [*scenarios(paths, seed), *extra]:
        compare(harness, tree, xml, outcomes, bounded=False, result=result)
    assert not result.mismatches, "\n".join(result.mismatches)
    assert result.compared >= 3, f"only {result} compared"


# --------------------------------------------------------------------------- the corpora


def _btcpp_reason(exc: Exception) -> str:
    text = str(exc)
    for pattern, reason in (
        (r"not recognized", "BT.CPP refuses: node not registered (v3-only or custom ID)"),
        (r"must have|children", "BT.CPP refuses: wrong number of children"),
        (r"providedPorts", "BT.CPP refuses: port unknown to the node"),
        (r"[Mm]issing (parameter|port)|[Mm]issing required", "BT.CPP: required port missing"),
        (r"[Ss]cript|[Vv]ariable", "BT.CPP: script error"),
        (r"[Cc]onvert|[Ii]nvalid|parse", "BT.CPP refuses: bad port value"),
    ):
        if re.search(pattern, text):
            return reason
    return "BT.CPP: other error"


@pytest.mark.shared
@pytest.mark.slow
def test_corpus_trees_match_btcpp(watchdog: None) -> None:
    if not CORPORA.is_dir():
        pytest.skip(f"no corpora at {CORPORA}")
    files = sorted(p for p in CORPORA.rglob("*.xml") if p.is_file())
    if not files:
        pytest.skip(f"no XML files under {CORPORA}")
    unreadable = 0
    seen: set[str] = set()
    trees_total = duplicates = not_qualifying = 0
    excluded: Counter[str] = Counter()
    non_builtin_ids: Counter[str] = Counter()
    harness = Harness()
    result = Outcome()
    compared_trees = 0
    for path in files:
        try:
            doc = read_file(path)
        except FormatError:
            unreadable += 1
            continue
        for tree in doc.trees:
            trees_total += 1
            if tree.content_hash in seen:
                duplicates += 1
                continue
            seen.add(tree.content_hash)
            reason = exclusion(tree)
            if reason == "non-built-in control or decorator":
                not_qualifying += 1
                non_builtin_ids.update(
                    {n.id for _, n in tree.walk() if not n.kind.is_leaf_kind
                     and n.kind is not Kind.SUBTREE and not catalog.is_btcpp_builtin(n.id)}
                )
                continue
            if reason is not None:
                excluded[reason] += 1
                continue
            try:
                xml = write_xml(prepare(tree))
                harness.factory.create_tree_from_text(xml)
            except FormatError:
                excluded["taskkb cannot write it as XML"] += 1
                continue
            except RuntimeError as exc:
                excluded[_btcpp_reason(exc)] += 1
                continue
            before = (result.compared, result.patched, result.skipped, len(result.mismatches))
            paths = leaf_paths(tree)
            try:
                for outcomes in scenarios(paths, int(tree.content_hash[:8], 16)):
                    compare(harness, tree, xml, outcomes, bounded=True, result=result)
            except RuntimeError as exc:  # an error BT.CPP raises while ticking
                result.compared, result.patched, result.skipped = before[:3]
                del result.mismatches[before[3]:]
                excluded[_btcpp_reason(exc)] += 1
                continue
            if result.compared == before[0]:
                excluded["never ends, whatever the leaves return"] += 1
            else:
                compared_trees += 1
    qualifying = compared_trees + sum(excluded.values())
    report = (
        f"{len(files)} files ({unreadable} unreadable), {trees_total} trees, {duplicates}"
        f" duplicates, {not_qualifying} with non-built-in controls/decorators"
        f" (top: {non_builtin_ids.most_common(6)}), {qualifying} qualifying:"
        f" {compared_trees} compared in {result.compared} scenarios ({result.patched} of them"
        f" never-ending ones made to end after {PREFIX_LEAVES} leaf ticks; {result.skipped}"
        f" that nothing ends skipped); excluded {dict(excluded)}"
    )
    print(report)
    assert not result.mismatches, f"{len(result.mismatches)} mismatches:\n" + "\n".join(
        result.mismatches[:20]
    )
    assert sum(excluded.values()) < qualifying, report
    assert compared_trees >= 200, report
