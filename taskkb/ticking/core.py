"""The shared simulation core: statuses, the run context, halting, pre-conditions, port
parsing, the node base class and the outcome table."""

from __future__ import annotations

from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from taskkb.catalog import canonical_id
from taskkb.errors import TaskKBError
from taskkb.tree import Node, Path, format_path

DEFAULT_MAX_TICKS = 10_000
DEFAULT_MAX_LEAF_TICKS = 10_000
# Node ticks (all kinds) allowed per leaf tick allowed: a guard against loops that tick no
# leaf inside one root tick (none is known; this keeps the run finite whatever happens).
_NODE_TICKS_PER_LEAF_TICK = 64

Outcomes = Mapping[str, bool | Sequence[bool]]


class Status(StrEnum):
    """The final status of a run, as BehaviorTree.CPP's ``NodeStatus`` names it."""

    SUCCESS = "SUCCESS"
    FAILURE = "FAILURE"
    RUNNING = "RUNNING"  # only when a bound cut the run
    SKIPPED = "SKIPPED"  # every child of the top node was skipped (v4 pre-conditions)


class OutcomeError(TaskKBError):
    """An outcome map that is not ``{key: bool | non-empty sequence of bools}``."""


@dataclass(frozen=True)
class Execution:
    """The result of running a tree.

    Attributes:
        status: the top node's final status.
        executed: the path (child indices from the top node) of every leaf execution, in
            tick order: actions, conditions, built-in leaves and unresolved sub-tree
            references. A leaf ticked again while it is ``RUNNING`` (only ``Sleep``) is
            listed once, when it starts.
        ticks: root ticks performed.
        truncated: a bound (``max_ticks`` or ``max_leaf_ticks``) cut the run.
        limit: which bound, when truncated.
    """

    status: Status
    executed: tuple[Path, ...]
    ticks: int
    truncated: bool
    limit: str | None = None


class _S(IntEnum):
    """BehaviorTree.CPP's NodeStatus, IDLE included."""

    IDLE = 0
    RUNNING = 1
    SUCCESS = 2
    FAILURE = 3
    SKIPPED = 4


IDLE, RUNNING, SUCCESS, FAILURE, SKIPPED = (_S.IDLE, _S.RUNNING, _S.SUCCESS, _S.FAILURE,
                                             _S.SKIPPED)
_COMPLETED = (SUCCESS, FAILURE)
_PUBLIC = {SUCCESS: Status.SUCCESS, FAILURE: Status.FAILURE, RUNNING: Status.RUNNING,
           SKIPPED: Status.SKIPPED, IDLE: Status.RUNNING}

Tick = Generator["_Sim", _S, _S]


class _Budget(Exception):
    """A bound was hit; carries which."""


# --------------------------------------------------------------------------- port parsing


def _is_bb(value: str | None) -> bool:
    """A blackboard pointer such as ``{goal}``."""
    if value is None:
        return False
    v = value.strip()
    return len(v) >= 3 and v[0] == "{" and v[-1] == "}"


def _int_port(node: Node, key: str, default: int | None) -> int | None:
    """An integer port, or ``default`` when absent, a blackboard pointer or not a number."""
    raw = node.port(key)
    if raw is None or _is_bb(raw):
        return default
    try:
        return int(raw.strip())
    except ValueError:
        try:
            return int(float(raw.strip()))
        except ValueError:
            return default


def _first_port(node: Node, keys: Sequence[str]) -> str | None:
    """The first of ``keys`` the node has."""
    for key in keys:
        if node.port(key) is not None:
            return key
    return None


def _bool_literal(raw: str | None) -> bool | None:
    """BehaviorTree.CPP's ``convertFromString<bool>``; ``None`` when not a literal."""
    if raw is None:
        return None
    v = raw.strip()
    if v in ("true", "True", "TRUE", "1"):
        return True
    if v in ("false", "False", "FALSE", "0"):
        return False
    return None


def _script_literal(raw: str | None) -> bool | None:
    """The value of a script that is a bare ``true``/``false`` or number; else ``None``."""
    if raw is None:
        return None
    v = raw.strip().rstrip(";").strip()
    if v == "true":
        return True
    if v == "false":
        return False
    try:
        return float(v) != 0.0
    except ValueError:
        return None


_STATUS_NAMES = {"IDLE": IDLE, "RUNNING": RUNNING, "SUCCESS": SUCCESS, "FAILURE": FAILURE,
                 "SKIPPED": SKIPPED}


def _status_port(node: Node, key: str, default: _S) -> _S:
    raw = node.port(key)
    if raw is None:
        return default
    st = _STATUS_NAMES.get(raw.strip().upper(), default)
    return FAILURE if st is IDLE else st  # an IDLE return would be a BT.CPP logic error


def _same_value(a: str, b: str) -> bool:
    """``details::CheckStringEquality``: equal text, or equal numbers."""
    if a == b:
        return True
    try:
        return float(a) == float(b)
    except ValueError:
        return False


# --------------------------------------------------------------------------- the run context


class _Ctx:
    """One run: the root tick number, the budgets and the record of executed leaves."""

    def __init__(self, max_ticks: int, max_leaf_ticks: int) -> None:
        self.max_ticks = max_ticks
        self.max_leaf_ticks = max_leaf_ticks
        self.max_node_ticks = max(1_000, max_leaf_ticks * _NODE_TICKS_PER_LEAF_TICK)
        self.root_tick = 0
        self.leaf_ticks = 0
        self.node_ticks = 0
        self.executed: list[Path] = []

    def record(self, sim: _Sim) -> None:
        """A leaf execution starts."""
        if self.leaf_ticks >= self.max_leaf_ticks:
            raise _Budget("max_leaf_ticks")
        self.leaf_ticks += 1
        self.executed.append(sim.path)

    def execute(self, top: _Sim) -> _S:
        """``top->executeTick()``, driven without recursion."""
        stack: list[tuple[_Sim, Tick]] = []
        result: _S | None = self._begin(top, stack)
        while stack:
            sim, gen = stack[-1]
            try:
                child = gen.send(result)  # type: ignore[arg-type]
            except StopIteration as stop:
                stack.pop()
                result = self._finish(sim, stop.value)
                continue
            result = self._begin(child, stack)
        assert result is not None
        return result

    def _begin(self, sim: _Sim, stack: list[tuple[_Sim, Tick]]) -> _S | None:
        """Start one ``executeTick``: a status when it completed at once, else ``None``."""
        self.node_ticks += 1
        if self.node_ticks > self.max_node_ticks:
            raise _Budget("max_node_ticks")
        if sim.pre:
            pre = _check_preconditions(sim)
            if pre is not None:
                return self._finish(sim, pre)
        if sim.leaf:
            return self._finish(sim, sim.tick_leaf(self))
        stack.append((sim, sim.tick(self)))
        return None

    @staticmethod
    def _finish(sim: _Sim, status: _S) -> _S:
        """The tail of ``TreeNode::executeTick`` (and ``DecoratorNode::executeTick``)."""
        if status is not SKIPPED:  # a skipped node keeps its IDLE state
            sim.status = status
        if sim.decorator and sim.children and sim.children[0].status in _COMPLETED:
            sim.children[0].status = IDLE
        return status


# --------------------------------------------------------------------------- halting


def _halt_node(top: _Sim) -> None:
    """``top->haltNode()``: iterative, since halts propagate down RUNNING chains."""
    stack = [top]
    while stack:
        sim = stack.pop()
        sim.halt_local()
        if sim.halt_children:
            for child in sim.children:
                if child.status is RUNNING:
                    stack.append(child)
                child.status = IDLE
        if sim.halt_self:
            sim.status = IDLE


def _halt_child(sim: _Sim, i: int) -> None:
    """``ControlNode::haltChild(i)`` / ``DecoratorNode::resetChild()``."""
    child = sim.children[i]
    if child.status is RUNNING:
        _halt_node(child)
    child.status = IDLE


def _reset_children(sim: _Sim, first: int = 0) -> None:
    """``ControlNode::resetChildren()`` (from ``first`` on: ``haltChildren(first)``)."""
    for i in range(first, len(sim.children)):
        _halt_child(sim, i)


_PRECONDITIONS = ("_failureIf", "_successIf", "_skipIf", "_while")


def _check_preconditions(sim: _Sim) -> _S | None:
    """``TreeNode::checkPreConditions``; non-literal scripts are taken as false (``_while``:
    true), i.e. as not interfering."""
    for key, value in sim.pre:
        truth = _script_literal(value)
        if sim.status in (IDLE, SKIPPED):
            if truth is None:
                truth = key == "_while"
            if truth:
                if key == "_failureIf":
                    return FAILURE
                if key == "_successIf":
                    return SUCCESS
                if key == "_skipIf":
                    return SKIPPED
            elif key == "_while":
                return SKIPPED
        elif sim.status is RUNNING and key == "_while" and truth is False:
            _halt_node(sim)
            return SKIPPED
    return None


# --------------------------------------------------------------------------- node classes


class _Sim:
    """The run-time state of one node (the C++ object BehaviorTree.CPP would build)."""

    leaf = False
    decorator = False  # DecoratorNode::executeTick resets a completed child
    halt_children = True  # halt() resets the children (ControlNode / DecoratorNode::halt)
    halt_self = True

    __slots__ = ("children", "node", "path", "pre", "status")

    def __init__(self, node: Node, path: Path) -> None:
        self.node = node
        self.path = path
        self.children: list[_Sim] = []
        self.status = IDLE
        self.pre = tuple(
            (k, node.port(k)) for k in _PRECONDITIONS if node.port(k) is not None
        )

    def setup(self, outcomes: _OutcomeTable) -> None:
        """Read ports and outcomes once the children are attached."""

    def tick(self, ctx: _Ctx) -> Tick:
        """``tick()``: yields each child to tick, receives its status, returns a status."""
        raise NotImplementedError
        yield self  # pragma: no cover

    def tick_leaf(self, ctx: _Ctx) -> _S:
        """A leaf's synchronous ``tick()``."""
        raise NotImplementedError

    def halt_local(self) -> None:
        """What this class's ``halt()`` resets besides children and status."""


# --------------------------------------------------------------------------- outcomes


class _OutcomeTable:
    """The validated outcome map; lookup precedence: path, then name, then ID."""

    def __init__(self, outcomes: Outcomes | None) -> None:
        self.table: dict[str, tuple[bool, ...]] = {}
        if outcomes is None:
            return
        if not isinstance(outcomes, Mapping):
            raise OutcomeError(
                f"outcomes must map leaf keys to bools, not {type(outcomes).__name__}"
            )
        for key, value in outcomes.items():
            if not isinstance(key, str):
                raise OutcomeError(f"outcome key {key!r} is not a string (path, name or ID)")
            self.table[key] = _outcome_values(key, value)

    def lookup(self, sim: _Sim, default: tuple[bool, ...]) -> tuple[bool, ...]:
        if not self.table:
            return default
        node = sim.node
        for key in (format_path(sim.path), node.name, node.id, canonical_id(node.id)):
            if key is not None and key in self.table:
                return self.table[key]
        return default


def _outcome_values(key: str, value: object) -> tuple[bool, ...]:
    if isinstance(value, bool):
        return (value,)
    if isinstance(value, Sequence) and not isinstance(value, str | bytes) and value and all(
        isinstance(v, bool) for v in value
    ):
        return tuple(value)
    raise OutcomeError(
        f"outcome for {key!r} must be true/false or a non-empty list of them, got {value!r}"
    )
