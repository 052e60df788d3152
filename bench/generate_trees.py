"""Generate BehaviorTree.CPP XML trees shaped like the real ones, for the benchmarks.

Usage::

    python bench/generate_trees.py OUT_DIR [--n 100000] [--seed 0] [--trees-per-file 1]
                                   [--v4-share 0.5] [--vocab auto|builtin|DIR] [--shard 1000]

Deterministic: tree ``i`` depends only on ``(seed, i)`` and the vocabulary, so the first
1,000 trees of a 100,000-tree run are the trees of a 1,000-tree run. Files go to
``OUT_DIR/SSS/tNNNNNNN.xml`` (``--shard`` files per sub-directory), one ``<BehaviorTree>``
per file by default (``--trees-per-file K`` puts K independent trees in one file). No other
file is written into ``OUT_DIR`` (a ``.json`` there would be ingested as a tree).

Shape, from the Ghzouli et al. BehaviorTree.CPP dataset (942 ``<BehaviorTree>`` elements of
579 readable files; nodes per tree counted as elements, sub-trees not expanded):

* nodes per tree resampled from that dataset's histogram (median 8, mean 11.9, 6 trees over
  100, max 186), sizes above 30 jittered by up to 15 %, capped at 190;
* fan-out from the dataset's histogram (one-child nodes made rarer, 80 % of them
  decorators, to make up for the ones the size budget forces), the extra nodes spread over
  the children with skewed weights; the result is close to the dataset: 57 % of nodes are
  leaves (dataset: 61 %), 24 % of inner nodes have one child (26 %), depth median 4, mean
  4.3, max 22 (3, 3.95, 20); 13 % of leaves conditions;
* control nodes and decorators with the dataset's relative frequencies (Sequence, Fallback,
  SequenceStar/SequenceWithMemory, RecoveryNode, ReactiveSequence, ReactiveFallback,
  PipelineSequence, Parallel, RoundRobin, IfThenElse; ForceSuccess, Repeat, Inverter,
  ForceFailure, RateController, RetryUntilSuccessful, Delay, KeepRunningUntilFailure,
  Timeout, ...), with their ports;
* action and condition IDs, and each ID's port names, harvested from the dataset when it is
  found (``--vocab auto``, the default; ``--vocab DIR`` names another corpus) or taken from a
  built-in robotics vocabulary (``--vocab builtin``), with Zipf-like frequencies;
* ``--v4-share`` of the files in v4 form (``BTCPP_format="4"``, compact, v4 spellings), the
  rest v3 (no or ``"3"`` format attribute, v3 spellings such as ``SequenceStar`` and
  ``RetryUntilSuccesful``, 40 % of them in the explicit form ``<Action ID="..."/>``); half
  of the files carry a ``<TreeNodesModel>``.

No ``<SubTree>`` references: every file is self-contained (the Ghzouli trees that use
sub-trees define them in the same file). Every tree has its own ``<BehaviorTree ID>``, so no
two trees have the same content (nothing is a duplicate on ingest).
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import random
import statistics
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

GHZOULI = Path(__file__).resolve().parents[2] / "shared" / "corpora" / "ghzouli-btcpp"

# Nodes per <BehaviorTree> in the Ghzouli BT.CPP dataset (elements below <BehaviorTree>).
SIZE_HISTOGRAM: dict[int, int] = {
    1: 27, 2: 68, 3: 71, 4: 102, 5: 68, 6: 55, 7: 50, 8: 59, 9: 31, 10: 26, 11: 34, 12: 38,
    13: 53, 14: 17, 15: 21, 16: 34, 17: 16, 18: 10, 19: 7, 20: 17, 21: 24, 22: 12, 23: 7,
    24: 10, 25: 3, 26: 10, 27: 6, 28: 4, 29: 8, 30: 6, 31: 3, 32: 4, 33: 3, 34: 2, 35: 1,
    36: 1, 38: 4, 39: 1, 40: 2, 42: 2, 43: 2, 44: 2, 45: 2, 46: 2, 50: 2, 54: 1, 55: 1, 58: 1,
    62: 1, 66: 1, 67: 2, 100: 1, 131: 1, 138: 1, 139: 2, 147: 1, 186: 1,
}
MAX_NODES = 190
# Children per node with children in the same dataset (one child: mostly decorators).
FANOUT_HISTOGRAM: dict[int, int] = {
    1: 250, 2: 1874, 3: 549, 4: 258, 5: 115, 6: 75, 7: 38, 8: 23, 9: 20, 10: 29, 11: 14,
    12: 5, 13: 3, 14: 5, 15: 3, 16: 1, 17: 1, 18: 7, 25: 1, 26: 1,
}
ONE_CHILD_DECORATOR = 0.8  # a one-child node is a decorator, else a one-child composite
SPLIT_SKEW = 2.5
CONDITION_SHARE = 0.13


@dataclass(frozen=True)
class Control:
    """A control node: v4 ID, v3 spelling, built-in (compact in every form), ports, arity."""

    v4: str
    v3: str
    builtin: bool
    weight: int
    ports: tuple[tuple[str, str], ...] = ()
    arity: tuple[int, int] | None = None  # (min, max) children, None: any


CONTROLS = (
    Control("Sequence", "Sequence", True, 1459),
    Control("Fallback", "Fallback", True, 658),
    Control("SequenceWithMemory", "SequenceStar", True, 328),
    Control("RecoveryNode", "RecoveryNode", False, 162, (("number_of_retries", "6"),), (2, 2)),
    Control("ReactiveSequence", "ReactiveSequence", True, 156),
    Control("ReactiveFallback", "ReactiveFallback", True, 137),
    Control("PipelineSequence", "PipelineSequence", False, 114),
    Control("Parallel", "Parallel", True, 71, (("success_count", "2"), ("failure_count", "1"))),
    Control("Fallback", "FallbackStar", True, 55),
    Control("RoundRobin", "RoundRobin", False, 30),
    Control("IfThenElse", "IfThenElse", True, 8, (), (2, 3)),
)
DECORATORS = (
    Control("ForceSuccess", "ForceSuccess", True, 161),
    Control("Repeat", "Repeat", True, 151, (("num_cycles", "3"),)),
    Control("Inverter", "Inverter", True, 134),
    Control("ForceFailure", "ForceFailure", True, 129),
    Control("RateController", "RateController", False, 104, (("hz", "1.0"),)),
    Control("RetryUntilSuccessful", "RetryUntilSuccesful", True, 94, (("num_attempts", "3"),)),
    Control("Delay", "Delay", True, 80, (("delay_msec", "500"),)),
    Control("KeepRunningUntilFailure", "KeepRunningUntilFailure", True, 67),
    Control("Timeout", "Timeout", True, 46, (("msec", "5000"),)),
    Control("Precondition", "BlackboardCheckInt", True, 37,
            (("if", "{battery} > 20"), ("else", "FAILURE"))),
    Control("DistanceController", "DistanceController", False, 16, (("distance", "1.0"),)),
    Control("SpeedController", "SpeedController", False, 12,
            (("min_rate", "0.1"), ("max_rate", "1.0"))),
)

# A built-in vocabulary for when no corpus is at hand: (ID, kind, port names).
BUILTIN_LEAVES: tuple[tuple[str, str, tuple[str, ...]], ...] = tuple(
    (name, kind, tuple(ports.split()) if ports else ())
    for name, kind, ports in (
        ("ComputePathToPose", "Action", "goal path planner_id"),
        ("FollowPath", "Action", "path controller_id"),
        ("NavigateToPose", "Action", "goal behavior_tree"),
        ("ClearEntireCostmap", "Action", "service_name"),
        ("Spin", "Action", "spin_dist"),
        ("BackUp", "Action", "backup_dist backup_speed"),
        ("Wait", "Action", "wait_duration"),
        ("MoveBase", "Action", "goal"),
        ("MoveArm", "Action", "target_pose"),
        ("MoveArmToHome", "Action", ""),
        ("OpenGripper", "Action", ""),
        ("CloseGripper", "Action", "force"),
        ("PickObject", "Action", "object_id grasp_pose"),
        ("PlaceObject", "Action", "object_id place_pose"),
        ("DetectObject", "Action", "object_class pose"),
        ("FindBall", "Action", "ball_location"),
        ("GraspBall", "Action", "ball_location"),
        ("ApproachObject", "Action", "target"),
        ("PourWater", "Action", "cup"),
        ("CutApple", "Action", "knife"),
        ("OpenDoor", "Action", "door_id"),
        ("PassThroughDoor", "Action", ""),
        ("CloseDoor", "Action", ""),
        ("UnlockDoor", "Action", "key"),
        ("SayText", "Action", "message"),
        ("TextToSpeech", "Action", "text"),
        ("PublishStatus", "Action", "topic message"),
        ("SetBlackboard", "Action", "output_key value"),
        ("Dock", "Action", "dock_id"),
        ("Undock", "Action", ""),
        ("ChargeBattery", "Action", "duration"),
        ("GoToWaypoint", "Action", "waypoint"),
        ("FollowWaypoints", "Action", "waypoints"),
        ("GetNextGoal", "Action", "goals goal"),
        ("TurnLeft", "Action", "angle"),
        ("TurnRight", "Action", "angle"),
        ("MoveForward", "Action", "distance speed"),
        ("StopRobot", "Action", ""),
        ("LookAt", "Action", "target"),
        ("ScanArea", "Action", "area"),
        ("TakePicture", "Action", "camera"),
        ("CalibrateCamera", "Action", "camera"),
        ("InitializeRobot", "Action", ""),
        ("LoadMap", "Action", "map_file"),
        ("LocalizeRobot", "Action", "initial_pose"),
        ("PlanTrajectory", "Action", "start goal trajectory"),
        ("ExecuteTrajectory", "Action", "trajectory"),
        ("PushButton", "Action", "button"),
        ("WipeTable", "Action", "table"),
        ("FetchCup", "Action", "cup"),
        ("DeliverItem", "Action", "item destination"),
        ("DropItem", "Action", "item"),
        ("ReportFailure", "Action", "reason"),
        ("AlwaysSuccess", "Action", ""),
        ("IsBatteryLow", "Condition", "min_battery battery_topic"),
        ("GoalReached", "Condition", "goal_reached_tol"),
        ("GoalUpdated", "Condition", ""),
        ("IsStuck", "Condition", ""),
        ("IsDoorOpen", "Condition", "door_id"),
        ("IsObjectDetected", "Condition", "object_class"),
        ("IsHoldingObject", "Condition", ""),
        ("IsPathValid", "Condition", "path"),
        ("BallFound", "Condition", ""),
        ("IsGripperOpen", "Condition", ""),
        ("IsCupFull", "Condition", "cup"),
        ("IsObstacleClose", "Condition", "distance"),
        ("IsRobotCharged", "Condition", ""),
        ("CheckCollision", "Condition", ""),
        ("IsPersonNearby", "Condition", "radius"),
    )
)

TASK_WORDS = (
    "Navigate", "Fetch", "Deliver", "Inspect", "Patrol", "Dock", "Pick", "Place", "Clean",
    "Pour", "Open", "Explore", "Follow", "Recover", "Serve", "Sort", "Charge", "Assemble",
)
TASK_OBJECTS = (
    "Cup", "Door", "Table", "Ball", "Box", "Shelf", "Room", "Kitchen", "Station", "Apple",
    "Bottle", "Waypoint", "Person", "Tool", "Drawer", "Corridor", "Tray", "Part",
)


@dataclass
class Leaf:
    """An action or condition ID as seen in a corpus, with the port sets it was used with."""

    id: str
    kind: str  # "Action" or "Condition"
    weight: float
    port_sets: list[tuple[tuple[str, str], ...]] = field(default_factory=list)


@dataclass
class Vocabulary:
    """Where leaves come from, and cumulative weights to draw them."""

    origin: str
    actions: list[Leaf]
    conditions: list[Leaf]

    def __post_init__(self) -> None:
        self._acc = {
            "Action": list(itertools.accumulate(x.weight for x in self.actions)),
            "Condition": list(itertools.accumulate(x.weight for x in self.conditions)),
        }

    def draw(self, rng: random.Random, kind: str) -> Leaf:
        pool = self.conditions if kind == "Condition" and self.conditions else self.actions
        acc = self._acc["Condition" if pool is self.conditions else "Action"]
        return pool[bisect.bisect_right(acc, rng.random() * acc[-1])]


def builtin_vocabulary() -> Vocabulary:
    """The built-in robotics vocabulary, Zipf-weighted in list order."""
    actions, conditions = [], []
    for rank, (name, kind, ports) in enumerate(BUILTIN_LEAVES, start=1):
        leaf = Leaf(name, kind, 1.0 / rank, [tuple((p, "") for p in ports)])
        (conditions if kind == "Condition" else actions).append(leaf)
    return Vocabulary("built-in list", actions, conditions)


def harvest_vocabulary(corpus: Path) -> Vocabulary:
    """Action and condition IDs (with frequencies and port sets) from a corpus of BT.CPP XML,
    read with taskkb's reader (sub-trees expanded, built-in control nodes left out)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from taskkb.errors import FormatError
    from taskkb.formats import read_file
    from taskkb.tree import Kind

    counts: Counter[tuple[str, str]] = Counter()
    ports: dict[tuple[str, str], set[tuple[tuple[str, str], ...]]] = {}
    for path in sorted(corpus.rglob("*.xml")):
        try:
            doc = read_file(path)
        except (FormatError, OSError):
            continue
        for tree in doc.trees:
            for _, node in tree.walk():
                if node.kind not in (Kind.ACTION, Kind.CONDITION):
                    continue
                if node.id in ("Action", "Condition") or not node.id.isidentifier():
                    continue
                key = (node.id, node.kind.value)
                counts[key] += 1
                ports.setdefault(key, set()).add(
                    tuple((k, v) for k, v in node.ports if k.isidentifier() and len(v) < 60)
                )
    if len(counts) < 20:
        raise SystemExit(f"{corpus}: fewer than 20 action IDs found; use --vocab builtin")
    actions, conditions = [], []
    for (name, kind), n in sorted(counts.items()):
        leaf = Leaf(name, kind, float(n), sorted(ports[(name, kind)]))
        (conditions if kind == "Condition" else actions).append(leaf)
    return Vocabulary(f"harvested from {corpus} ({len(counts)} IDs)", actions, conditions)


def load_vocabulary(spec: str) -> Vocabulary:
    """``auto`` (the Ghzouli corpus when present, else built-in), ``builtin`` or a DIR."""
    if spec == "builtin":
        return builtin_vocabulary()
    if spec == "auto":
        return harvest_vocabulary(GHZOULI) if GHZOULI.is_dir() else builtin_vocabulary()
    return harvest_vocabulary(Path(spec))


def _cumulative(hist: dict[int, int]) -> tuple[list[int], list[int]]:
    keys = sorted(hist)
    return keys, list(itertools.accumulate(hist[k] for k in keys))


_SIZES = _cumulative(SIZE_HISTOGRAM)
_FANOUTS = _cumulative(FANOUT_HISTOGRAM)
_CTRL_ACC = list(itertools.accumulate(c.weight for c in CONTROLS))
_DEC_ACC = list(itertools.accumulate(c.weight for c in DECORATORS))


def _draw_hist(rng: random.Random, table: tuple[list[int], list[int]]) -> int:
    keys, acc = table
    return keys[bisect.bisect_right(acc, rng.random() * acc[-1] - 1e-9)]


def draw_size(rng: random.Random) -> int:
    """Nodes in one tree: the corpus histogram, the tail jittered, capped."""
    n = _draw_hist(rng, _SIZES)
    if n > 30:
        n = round(n * rng.uniform(0.85, 1.15))
    return max(1, min(MAX_NODES, n))


@dataclass
class Style:
    """How one file is written."""

    v4: bool
    explicit: bool  # v3 explicit form: <Action ID="X"/>
    model: bool  # a <TreeNodesModel>
    indent: str


class _Writer:
    """Builds one tree's XML as it draws it (no intermediate objects: fast enough for 10^5)."""

    def __init__(self, rng: random.Random, vocab: Vocabulary, style: Style) -> None:
        self.rng = rng
        self.vocab = vocab
        self.style = style
        self.lines: list[str] = []
        self.used: dict[str, Leaf] = {}
        self.leaves = 0
        self.depth = 0

    def _value(self, key: str, seen: str) -> str:
        rng = self.rng
        if seen.startswith("{") and seen.endswith("}"):
            return seen
        try:
            x = float(seen)
        except ValueError:
            if seen:
                return seen
            return f"{{{key}}}" if rng.random() < 0.7 else f"{rng.uniform(0, 10):.2f}"
        return f"{x * rng.uniform(0.5, 2.0):.2f}" if not x.is_integer() else str(
            max(0, round(x * rng.uniform(0.5, 2.0)))
        )

    def _attrs(self, name: str | None, ports: Sequence[tuple[str, str]]) -> str:
        out = f" name={quoteattr(name)}" if name else ""
        for key, seen in ports:
            out += f" {key}={quoteattr(self._value(key, seen))}"
        return out

    def leaf(self, depth: int) -> None:
        rng = self.rng
        kind = "Condition" if rng.random() < CONDITION_SHARE else "Action"
        leaf = self.vocab.draw(rng, kind)
        self.used[leaf.id] = leaf
        self.leaves += 1
        self.depth = max(self.depth, depth)
        ports = rng.choice(leaf.port_sets) if leaf.port_sets else ()
        name = f"{leaf.id}_{rng.randrange(100)}" if rng.random() < 0.2 else None
        pad = self.style.indent * depth
        if self.style.explicit:
            self.lines.append(f'{pad}<{leaf.kind} ID="{leaf.id}"{self._attrs(name, ports)}/>')
        else:
            self.lines.append(f"{pad}<{leaf.id}{self._attrs(name, ports)}/>")

    def _open(self, node: Control, depth: int, decorator: bool) -> str:
        tag = node.v4 if self.style.v4 else node.v3
        name = f"{tag}_{self.rng.randrange(100)}" if self.rng.random() < 0.25 else None
        attrs = self._attrs(name, node.ports)
        pad = self.style.indent * depth
        if self.style.explicit and not node.builtin:
            wrapper = "Decorator" if decorator else "Control"
            self.lines.append(f'{pad}<{wrapper} ID="{tag}"{attrs}>')
            return f"{pad}</{wrapper}>"
        self.lines.append(f"{pad}<{tag}{attrs}>")
        return f"{pad}</{tag}>"

    def node(self, n: int, depth: int) -> None:
        """Write a sub-tree of exactly ``n`` nodes."""
        rng = self.rng
        if n == 1:
            self.leaf(depth)
            return
        m = min(_draw_hist(rng, _FANOUTS), n - 1)
        if m == 1 and rng.random() < ONE_CHILD_DECORATOR:
            dec = DECORATORS[bisect.bisect_right(_DEC_ACC, rng.random() * _DEC_ACC[-1])]
            close = self._open(dec, depth, decorator=True)
            self.node(n - 1, depth + 1)
            self.lines.append(close)
            return
        ctrl = CONTROLS[bisect.bisect_right(_CTRL_ACC, rng.random() * _CTRL_ACC[-1])]
        budget = n - 1
        if ctrl.arity is not None and budget >= ctrl.arity[0]:
            m = rng.randint(ctrl.arity[0], min(ctrl.arity[1], budget))
        # Each child at least one node; the rest spread with skewed weights, so most
        # children are leaves and a few carry the depth, as in real trees.
        weights = [rng.expovariate(1.0) ** SPLIT_SKEW for _ in range(m)]
        shares = [0] * m
        for i in rng.choices(range(m), weights, k=budget - m):
            shares[i] += 1
        close = self._open(ctrl, depth, decorator=False)
        for s in shares:
            self.node(1 + s, depth + 1)
        self.lines.append(close)


def tree_xml(index: int, seed: int, vocab: Vocabulary, style: Style,
             depth: int = 1) -> tuple[str, str, _Writer, int]:
    """One ``<BehaviorTree>`` element: its ID, XML, writer (leaves used, counts), size."""
    rng = random.Random(seed * 1_000_003 + index)
    n = draw_size(rng)
    tree_id = f"{rng.choice(TASK_WORDS)}{rng.choice(TASK_OBJECTS)}{index:07d}"
    w = _Writer(rng, vocab, style)
    w.node(n, depth + 1)
    pad = style.indent * depth
    body = "\n".join([f'{pad}<BehaviorTree ID="{tree_id}">', *w.lines, f"{pad}</BehaviorTree>"])
    w.depth -= depth  # levels below <BehaviorTree>: a lone leaf has depth 1
    return tree_id, body, w, n


def _model_xml(used: dict[str, Leaf], indent: str) -> list[str]:
    lines = [f"{indent}<TreeNodesModel>"]
    for leaf in sorted(used.values(), key=lambda x: x.id):
        keys = sorted({k for ps in leaf.port_sets for k, _ in ps})
        if keys:
            lines.append(f'{indent * 2}<{leaf.kind} ID="{leaf.id}">')
            lines.extend(f'{indent * 3}<input_port name="{k}"/>' for k in keys)
            lines.append(f"{indent * 2}</{leaf.kind}>")
        else:
            lines.append(f'{indent * 2}<{leaf.kind} ID="{leaf.id}"/>')
    lines.append(f"{indent}</TreeNodesModel>")
    return lines


@dataclass(frozen=True, slots=True)
class TreeStats:
    """What one generated tree is: nodes, leaves, depth (levels), form."""

    nodes: int
    leaves: int
    depth: int
    v4: bool
    explicit: bool


def file_xml(first: int, count: int, seed: int, vocab: Vocabulary,
             v4_share: float) -> tuple[str, list[TreeStats]]:
    """One file holding trees ``first .. first+count-1``: its XML and the trees' stats."""
    rng = random.Random(seed * 7_919 + first)
    v4 = rng.random() < v4_share
    style = Style(v4=v4, explicit=not v4 and rng.random() < 0.4, model=rng.random() < 0.5,
                  indent=rng.choice(("    ", "  ")))
    ind = style.indent
    bodies: list[str] = []
    used: dict[str, Leaf] = {}
    stats: list[TreeStats] = []
    ids: list[str] = []
    for i in range(first, first + count):
        tree_id, body, writer, n = tree_xml(i, seed, vocab, style)
        bodies.append(body)
        used.update(writer.used)
        stats.append(TreeStats(n, writer.leaves, writer.depth, v4, style.explicit))
        ids.append(tree_id)
    fmt = ' BTCPP_format="4"' if v4 else (' BTCPP_format="3"' if rng.random() < 0.2 else "")
    head = '<?xml version="1.0" encoding="UTF-8"?>\n' if rng.random() < 0.7 else ""
    lines = [f'{head}<root{fmt} main_tree_to_execute="{ids[0]}">']
    if rng.random() < 0.2:
        lines.append(f"{ind}<!-- generated by taskkb bench/generate_trees.py -->")
    lines.extend(bodies)
    if style.model:
        lines.extend(_model_xml(used, ind))
    lines.append("</root>\n")
    return "\n".join(lines), stats


def generate(
    out: Path,
    n: int,
    seed: int = 0,
    trees_per_file: int = 1,
    v4_share: float = 0.5,
    vocab: Vocabulary | None = None,
    shard: int = 1000,
) -> Iterator[tuple[Path, list[TreeStats]]]:
    """Write the files; yields each path with the stats of its trees."""
    vocab = vocab or builtin_vocabulary()
    for f, first in enumerate(range(0, n, trees_per_file)):
        count = min(trees_per_file, n - first)
        text, stats = file_xml(first, count, seed, vocab, v4_share)
        d = out / f"{f // shard:03d}"
        if f % shard == 0:
            d.mkdir(parents=True, exist_ok=True)
        path = d / f"t{first:07d}.xml"
        path.write_text(text, encoding="utf-8")
        yield path, stats


# The same figures measured on the Ghzouli dataset (lxml, elements below <BehaviorTree>).
GHZOULI_SHAPE = {"depth median": 3.0, "depth mean": 3.95, "depth max": 20.0,
                 "leaf share": 0.61}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="directory to write the files into")
    ap.add_argument("--n", type=int, default=100_000, help="number of trees (100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trees-per-file", type=int, default=1)
    ap.add_argument("--v4-share", type=float, default=0.5)
    ap.add_argument("--vocab", default="auto", help="auto, builtin or a corpus directory")
    ap.add_argument("--shard", type=int, default=1000, help="files per sub-directory")
    args = ap.parse_args(argv)
    if args.out.exists() and any(args.out.iterdir()):
        ap.error(f"{args.out} is not empty")
    t0 = time.perf_counter()
    vocab = load_vocabulary(args.vocab)
    trees: list[TreeStats] = []
    files = 0
    for _, s in generate(args.out, args.n, args.seed, args.trees_per_file, args.v4_share,
                         vocab, args.shard):
        trees.extend(s)
        files += 1
    took = time.perf_counter() - t0
    print(f"vocabulary: {vocab.origin}: {len(vocab.actions)} actions, "
          f"{len(vocab.conditions)} conditions")
    print(f"wrote {len(trees)} trees in {files} files ({args.trees_per_file} per file) "
          f"to {args.out} in {took:.1f} s; {sum(t.v4 for t in trees)} trees in v4 form, "
          f"{sum(t.explicit for t in trees)} in v3 explicit form\n")
    sizes = [t.nodes for t in trees]
    depths = [t.depth for t in trees]
    ref = [k for k, c in SIZE_HISTOGRAM.items() for _ in range(c)]
    rows = [
        ("nodes median", statistics.median(sizes), statistics.median(ref)),
        ("nodes mean", statistics.mean(sizes), statistics.mean(ref)),
        ("nodes max", max(sizes), max(ref)),
        ("share over 100 nodes", sum(s > 100 for s in sizes) / len(sizes),
         sum(s > 100 for s in ref) / len(ref)),
        ("depth median", statistics.median(depths), GHZOULI_SHAPE["depth median"]),
        ("depth mean", statistics.mean(depths), GHZOULI_SHAPE["depth mean"]),
        ("depth max", max(depths), GHZOULI_SHAPE["depth max"]),
        ("leaf share", sum(t.leaves for t in trees) / sum(sizes), GHZOULI_SHAPE["leaf share"]),
    ]
    print("| per tree | generated | Ghzouli BT.CPP |")
    print("|---|---|---|")
    for label, mine, theirs in rows:
        fmt = ".2%" if "share" in label else ".1f"
        print(f"| {label} | {mine:{fmt}} | {theirs:{fmt}} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
