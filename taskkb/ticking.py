"""A tick simulator whose tick order is BehaviorTree.CPP v4's own (what Alg. 2 "runs").

:func:`run` executes a tree the way ``BT::Tree::tickWhileRunning()`` of BehaviorTree.CPP 4.x
does, with every leaf completing synchronously (as a ``register_simple_action`` callback
does): actions and conditions succeed unless an outcome map says otherwise. The result lists
every leaf ticked, in order, as paths from the top node.

Each node keeps the state its C++ class keeps (child index, counters, status), and parents
halt and reset children exactly where BehaviorTree.CPP does, so reactive re-ticks, the
``RUNNING`` that ``SequenceWithMemory``/``Repeat``/``RetryUntilSuccessful`` return between
children or iterations, and ``SKIPPED`` all come out as in BehaviorTree.CPP. Time does not
pass inside a root tick; every timer (``Delay``, ``Sleep``) has expired by the next root tick;
a ``Timeout`` never fires. Scripts and blackboard entries are not evaluated: literal
``true``/``false`` scripts are, anything else is looked up in the outcome map. See
``docs/ticking.md`` for the rules per node type and the differential test against
BehaviorTree.CPP itself.

The run is iterative (no recursion however deep the tree) and bounded by ``max_ticks`` root
ticks and ``max_leaf_ticks`` leaf ticks; a run cut by a bound is ``truncated``.
"""

from __future__ import annotations

from collections.abc import Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from taskkb.catalog import canonical_id
from taskkb.errors import TaskKBError
from taskkb.tree import Kind, Node, Path, Tree, format_path

__all__ = [
    "DEFAULT_MAX_LEAF_TICKS",
    "DEFAULT_MAX_TICKS",
    "Execution",
    "OutcomeError",
    "Outcomes",
    "Status",
    "executed_actions",
    "run",
]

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


class _Leaf(_Sim):
    """An action, a condition or an unresolved sub-tree: the outcome map decides."""

    leaf = True
    __slots__ = ("count", "values")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.values = outcomes.lookup(self, (True,))
        self.count = 0

    def tick_leaf(self, ctx: _Ctx) -> _S:
        ctx.record(self)
        value = self.values[min(self.count, len(self.values) - 1)]
        self.count += 1
        return SUCCESS if value else FAILURE


class _Fixed(_Leaf):
    """A built-in leaf with a fixed result (AlwaysSuccess, SetBlackboard, Script, ...)."""

    __slots__ = ("result",)

    def __init__(self, node: Node, path: Path, result: _S) -> None:
        super().__init__(node, path)
        self.result = result

    def setup(self, outcomes: _OutcomeTable) -> None:
        pass

    def tick_leaf(self, ctx: _Ctx) -> _S:
        ctx.record(self)
        return self.result


class _ScriptCondition(_Leaf):
    """ScriptCondition: a literal ``code`` decides, else the outcome map (default true)."""

    __slots__ = ()

    def setup(self, outcomes: _OutcomeTable) -> None:
        literal = _script_literal(self.node.port("code"))
        self.values = (literal,) if literal is not None else outcomes.lookup(self, (True,))
        self.count = 0


class _WasEntryUpdated(_Leaf):
    """WasEntryUpdated: no entry is ever written here, so false unless the map says so."""

    __slots__ = ()

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.values = outcomes.lookup(self, (False,))
        self.count = 0


class _Sleep(_Leaf):
    """Sleep: ``RUNNING`` for one root tick when ``msec`` > 0 (the timer then expired)."""

    __slots__ = ("msec", "started_at")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.msec = _int_port(self.node, "msec", 1) or 0
        self.started_at = 0

    def tick_leaf(self, ctx: _Ctx) -> _S:
        if self.status is not RUNNING:  # onStart()
            ctx.record(self)
            if self.msec <= 0:
                return SUCCESS
            self.started_at = ctx.root_tick
            return RUNNING
        return SUCCESS if ctx.root_tick > self.started_at else RUNNING  # onRunning()


class _Const(_Sim):
    """A childless control or decorator (BehaviorTree.CPP refuses these): a fixed status."""

    leaf = True
    __slots__ = ("result",)

    def __init__(self, node: Node, path: Path, result: _S) -> None:
        super().__init__(node, path)
        self.result = result

    def tick_leaf(self, ctx: _Ctx) -> _S:
        return self.result


# ----- controls


class _Sequence(_Sim):
    """Sequence (and AsyncSequence, and unknown controls); the base of the other two
    ordered controls, which differ only in the class attributes below."""

    asynch = False  # AsyncSequence/AsyncFallback: yield (RUNNING) between children
    memory = False  # SequenceWithMemory: keep the place on stop and on halt; yield between
    stop_on = FAILURE  # the child status that ends the node early (and is returned)
    finish = SUCCESS  # what the node returns once every child has run
    __slots__ = ("idx", "skipped")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.idx = 0
        self.skipped = 0

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        if self.status in (IDLE, SKIPPED):
            self.skipped = 0
        self.status = RUNNING
        while self.idx < n:
            child = self.children[self.idx]
            prev = child.status
            st = yield child
            if st is RUNNING:
                return RUNNING
            if st is self.stop_on:
                if self.memory:
                    _reset_children(self, self.idx)
                else:
                    _reset_children(self)
                    self.idx = 0
                return st
            self.idx += 1
            if st is SKIPPED:
                self.skipped += 1
            elif (self.asynch or self.memory) and prev is IDLE and self.idx < n:
                return RUNNING  # emitWakeUpSignal(): ticked again at once
        all_skipped = self.skipped == n
        if self.idx == n:
            _reset_children(self)
            self.idx = 0
            self.skipped = 0
        return SKIPPED if all_skipped else self.finish

    def halt_local(self) -> None:
        if not self.memory:  # BT.CPP 4 leaves SequenceWithMemory's current_child_idx_ alone
            self.idx = 0
            self.skipped = 0


class _AsyncSequence(_Sequence):
    asynch = True
    __slots__ = ()


class _SequenceWithMemory(_Sequence):
    """SequenceWithMemory: keeps its place on failure and on halt; yields between children."""

    memory = True
    __slots__ = ()


class _Fallback(_Sequence):
    """Fallback (and AsyncFallback, FallbackStar)."""

    stop_on = SUCCESS
    finish = FAILURE
    __slots__ = ()


class _AsyncFallback(_Fallback):
    asynch = True
    __slots__ = ()


class _Reactive(_Sim):
    """ReactiveSequence (``stop_on`` FAILURE) / ReactiveFallback (``stop_on`` SUCCESS)."""

    stop_on = FAILURE
    __slots__ = ("running_child",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.running_child = -1

    def tick(self, ctx: _Ctx) -> Tick:
        all_skipped = True
        if self.status is IDLE:
            self.running_child = -1
        self.status = RUNNING
        for i, child in enumerate(self.children):
            st = yield child
            all_skipped = all_skipped and st is SKIPPED
            if st is RUNNING:
                for j in range(len(self.children)):
                    if j != i:
                        _halt_child(self, j)
                if self.running_child == -1:
                    self.running_child = i
                return RUNNING
            if st is self.stop_on:
                _reset_children(self)
                return st
            if st is SKIPPED:
                _halt_child(self, i)
        _reset_children(self)
        if all_skipped:
            return SKIPPED
        return SUCCESS if self.stop_on is FAILURE else FAILURE

    def halt_local(self) -> None:
        self.running_child = -1


class _ReactiveFallback(_Reactive):
    stop_on = SUCCESS
    __slots__ = ()


class _Parallel(_Sim):
    """Parallel: ``success_count`` (default -1: all), ``failure_count`` (default 1); v3.8's
    ``success_threshold``/``failure_threshold`` alike; early v3's ``threshold`` = success
    count, failing once success is out of reach."""

    __slots__ = ("completed", "fail_raw", "failures", "succ_raw", "successes")

    def setup(self, outcomes: _OutcomeTable) -> None:
        n = len(self.children)
        node = self.node
        succ = _first_port(node, ("success_count", "success_threshold"))
        fail = _first_port(node, ("failure_count", "failure_threshold"))
        threshold = _int_port(node, "threshold", None)
        if succ is None and threshold is not None:
            self.succ_raw = threshold
            self.fail_raw = _int_port(node, fail, None) if fail else None
            if self.fail_raw is None:
                self.fail_raw = max(1, n - self._resolve(threshold) + 1)
        else:
            self.succ_raw = _int_port(node, succ, -1) if succ else -1
            self.fail_raw = _int_port(node, fail, 1) if fail else 1
        self.completed: set[int] = set()
        self.successes = 0
        self.failures = 0

    def _resolve(self, raw: int | None) -> int:
        n = len(self.children)
        value = raw if raw is not None else -1
        if value < 0:
            value = max(n + value + 1, 0)
        return min(value, n)  # BT.CPP throws when a threshold exceeds the children

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        need = self._resolve(self.succ_raw)
        fail_at = self._resolve(self.fail_raw)
        self.status = RUNNING
        skipped = 0
        for i in range(n):
            if i not in self.completed:
                st = yield self.children[i]
                if st is SKIPPED:
                    skipped += 1
                elif st is SUCCESS:
                    self.completed.add(i)
                    self.successes += 1
                elif st is FAILURE:
                    self.completed.add(i)
                    self.failures += 1
            if self.successes >= need or (
                (self.succ_raw is None or self.succ_raw < 0) and self.successes + skipped >= need
            ):
                self.halt_local()
                _reset_children(self)
                return SUCCESS
            if n - self.failures < need or self.failures == fail_at:
                self.halt_local()
                _reset_children(self)
                return FAILURE
        return SKIPPED if skipped == n else RUNNING

    def halt_local(self) -> None:
        self.completed.clear()
        self.successes = 0
        self.failures = 0


class _ParallelAll(_Sim):
    """ParallelAll: every child runs to completion; FAILURE once ``max_failures`` failed."""

    __slots__ = ("completed", "failures", "threshold")

    def setup(self, outcomes: _OutcomeTable) -> None:
        n = len(self.children)
        raw = _int_port(self.node, "max_failures", 1)
        raw = 1 if raw is None else raw
        self.threshold = min(max(n + raw + 1, 0) if raw < 0 else raw, n)
        self.completed: set[int] = set()
        self.failures = 0

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        skipped = 0
        self.status = RUNNING
        for i in range(n):
            if i in self.completed:
                continue
            st = yield self.children[i]
            if st is SUCCESS:
                self.completed.add(i)
            elif st is FAILURE:
                self.completed.add(i)
                self.failures += 1
            elif st is SKIPPED:
                skipped += 1
        if skipped == n:
            return SKIPPED
        if skipped + len(self.completed) >= n:
            _reset_children(self)
            self.completed.clear()
            result = FAILURE if self.failures >= self.threshold else SUCCESS
            self.failures = 0
            return result
        return RUNNING

    def halt_local(self) -> None:
        self.completed.clear()
        self.failures = 0


class _IfThenElse(_Sim):
    """IfThenElse: child 0 decides between child 1 and child 2 (or FAILURE)."""

    __slots__ = ("child_idx",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.child_idx = 0

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        self.status = RUNNING
        if self.child_idx == 0:
            cond = yield self.children[0]
            if cond is RUNNING:
                return RUNNING
            if cond is SUCCESS:
                self.child_idx = 1
            elif cond is FAILURE:
                if n == 3:
                    self.child_idx = 2
                else:
                    return FAILURE
            else:
                return SKIPPED  # BT.CPP raises a logic error here
        st = yield self.children[self.child_idx]
        if st is RUNNING:
            return RUNNING
        _reset_children(self)
        self.child_idx = 0
        return st

    def halt_local(self) -> None:
        self.child_idx = 0


class _WhileDoElse(_Sim):
    """WhileDoElse: child 0 is re-checked every tick; halts the branch not taken."""

    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        self.status = RUNNING
        cond = yield self.children[0]
        if cond is RUNNING:
            return RUNNING
        if cond is SUCCESS:
            if n == 3:
                _halt_child(self, 2)
            st = yield self.children[1]
        elif cond is FAILURE:
            if n == 3:
                _halt_child(self, 1)
                st = yield self.children[2]
            else:
                st = FAILURE
        else:
            st = SKIPPED  # BT.CPP returns IDLE here, which its parent rejects
        if st is RUNNING:
            return RUNNING
        _reset_children(self)
        return st


class _Switch(_Sim):
    """SwitchN: a literal ``variable`` is compared with the cases; a blackboard one is
    unset here, so the default (last) child runs."""

    __slots__ = ("match", "running_child")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.running_child = -1
        ncases = len(self.children) - 1
        self.match = ncases
        variable = self.node.port("variable")
        if variable is not None and not _is_bb(variable):
            for i in range(ncases):
                case = self.node.port(f"case_{i + 1}")
                if case is not None and not _is_bb(case) and _same_value(variable, case):
                    self.match = i
                    break

    def tick(self, ctx: _Ctx) -> Tick:
        if self.running_child not in (-1, self.match):
            _halt_child(self, self.running_child)
        st = yield self.children[self.match]
        if st is SKIPPED:
            self.running_child = -1
            return SKIPPED
        if st is RUNNING:
            self.running_child = self.match
        else:
            _reset_children(self)
            self.running_child = -1
        return st

    def halt_local(self) -> None:
        self.running_child = -1


class _TryCatch(_Sim):
    """TryCatch (BT.CPP > 4.8): children 0..N-2 as a sequence; on failure the last child
    runs and the node fails (``catch_on_halt`` is not simulated)."""

    __slots__ = ("idx", "in_catch", "skipped")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.idx = 0
        self.skipped = 0
        self.in_catch = False

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        if self.status in (IDLE, SKIPPED):
            self.skipped = 0
            self.in_catch = False
        self.status = RUNNING
        while True:
            if self.in_catch:
                st = yield self.children[-1]
                if st is RUNNING:
                    return RUNNING
                _reset_children(self)
                self.idx = 0
                self.in_catch = False
                return FAILURE
            failed = False
            while self.idx < n - 1:
                st = yield self.children[self.idx]
                if st is RUNNING:
                    return RUNNING
                if st is FAILURE:
                    _reset_children(self)
                    self.idx = 0
                    self.in_catch = True
                    failed = True
                    break
                self.idx += 1
                if st is SKIPPED:
                    self.skipped += 1
            if not failed:
                all_skipped = self.skipped == n - 1
                _reset_children(self)
                self.idx = 0
                self.skipped = 0
                return SKIPPED if all_skipped else SUCCESS

    def halt_local(self) -> None:
        self.idx = 0
        self.skipped = 0
        self.in_catch = False


class _PipelineSequence(_Sim):
    """Nav2 PipelineSequence: re-ticks earlier children while a later one is RUNNING."""

    __slots__ = ("last",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.last = 0

    def tick(self, ctx: _Ctx) -> Tick:
        skipped = 0
        for i, child in enumerate(self.children):
            st = yield child
            if st is FAILURE:
                _reset_children(self)
                self.last = 0
                return FAILURE
            if st is SKIPPED:
                skipped += 1
            elif st is RUNNING and i >= self.last:
                self.last = i
                return RUNNING
        _reset_children(self)
        self.last = 0
        return SKIPPED if skipped == len(self.children) else SUCCESS

    def halt_local(self) -> None:
        self.last = 0


class _RecoveryNode(_Sim):
    """Nav2 RecoveryNode: child 0; on failure child 1 then child 0 again, up to
    ``number_of_retries`` (default 1) times."""

    __slots__ = ("idx", "retries", "tries")

    def setup(self, outcomes: _OutcomeTable) -> None:
        r = _int_port(self.node, "number_of_retries", 1)
        self.retries = 1 if r is None else r
        self.idx = 0
        self.tries = 0

    def tick(self, ctx: _Ctx) -> Tick:
        self.status = RUNNING
        while self.idx < 2 and self.tries <= self.retries:
            st = yield self.children[self.idx]
            if st is RUNNING:
                return RUNNING
            if self.idx == 0:
                if st is SUCCESS:
                    _halt_node(self)
                    return SUCCESS
                if st is FAILURE and self.tries < self.retries:
                    _halt_child(self, 0)
                    self.idx = 1
                    continue
                _halt_node(self)
                return FAILURE  # retries exhausted (SKIPPED: Nav2 throws)
            if st is SUCCESS:
                _halt_child(self, 1)
                self.tries += 1
                self.idx = 0
                continue
            _halt_node(self)
            return FAILURE
        _halt_node(self)
        return FAILURE

    def halt_local(self) -> None:
        self.idx = 0
        self.tries = 0


class _RoundRobin(_Sim):
    """Nav2 RoundRobin: like a fallback that resumes after the child that last succeeded."""

    __slots__ = ("failed", "idx")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.idx = 0
        self.failed = 0

    def tick(self, ctx: _Ctx) -> Tick:
        n = len(self.children)
        self.status = RUNNING
        while self.failed < n:
            st = yield self.children[self.idx]
            if st is RUNNING:
                return RUNNING
            self.idx = (self.idx + 1) % n
            if st is SUCCESS:
                self.failed = 0
                _reset_children(self)
                return SUCCESS
            self.failed += 1  # FAILURE (SKIPPED: Nav2 throws)
        _halt_node(self)
        return FAILURE

    def halt_local(self) -> None:
        self.idx = 0
        self.failed = 0


# ----- decorators


class _Decorator(_Sim):
    """Unknown decorators and SubTree: tick the child, pass its status through."""

    decorator = True
    __slots__ = ()

    @property
    def child(self) -> _Sim:
        return self.children[0]

    def tick(self, ctx: _Ctx) -> Tick:
        if self.status is IDLE:
            self.status = RUNNING
        st = yield self.child
        if st in _COMPLETED:
            _halt_child(self, 0)
        return st


class _Inverter(_Decorator):
    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        self.status = RUNNING
        st = yield self.child
        if st is SUCCESS:
            _halt_child(self, 0)
            return FAILURE
        if st is FAILURE:
            _halt_child(self, 0)
            return SUCCESS
        return st


class _Force(_Decorator):
    """ForceSuccess / ForceFailure."""

    result = SUCCESS
    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        self.status = RUNNING
        st = yield self.child
        if st in _COMPLETED:
            _halt_child(self, 0)
            return self.result
        return st


class _ForceFailure(_Force):
    result = FAILURE
    __slots__ = ()


class _Repeat(_Decorator):
    """Repeat ``num_cycles`` (-1: forever) successes; RUNNING between iterations. The base
    of RetryUntilSuccessful, which differs only in the class attributes below."""

    port = "num_cycles"  # how many times ``counted`` is wanted (-1: forever)
    counted = SUCCESS  # the child status that counts and ticks the child again
    ends_on = FAILURE  # the child status that ends the loop at once (and is returned)
    __slots__ = ("count", "limit")

    def setup(self, outcomes: _OutcomeTable) -> None:
        c = _int_port(self.node, self.port, 1)
        self.limit = 1 if c is None else c
        self.count = 0

    def tick(self, ctx: _Ctx) -> Tick:
        loop = self.count < self.limit or self.limit == -1
        self.status = RUNNING
        while loop:
            prev = self.child.status
            st = yield self.child
            if st is self.counted:
                self.count += 1
                loop = self.count < self.limit or self.limit == -1
                _halt_child(self, 0)
                if prev is IDLE and loop:
                    return RUNNING  # emitWakeUpSignal(): ticked again at once
            elif st is self.ends_on:
                self.count = 0
                _halt_child(self, 0)
                return st
            elif st is RUNNING:
                return RUNNING
            else:
                _halt_child(self, 0)
                return SKIPPED
        self.count = 0
        return self.counted

    def halt_local(self) -> None:
        self.count = 0


class _Retry(_Repeat):
    """RetryUntilSuccessful ``num_attempts`` (-1: forever); RUNNING between attempts."""

    port = "num_attempts"
    counted = FAILURE
    ends_on = SUCCESS
    __slots__ = ()


class _KeepRunningUntilFailure(_Decorator):
    """KeepRunningUntilFailure: RUNNING after each success (no wake-up), FAILURE at last."""

    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        self.status = RUNNING
        st = yield self.child
        if st is FAILURE:
            _halt_child(self, 0)
            return FAILURE
        if st is SUCCESS:
            _halt_child(self, 0)
        return RUNNING  # SKIPPED too: BT.CPP returns status(), i.e. RUNNING


class _RunOnce(_Decorator):
    """RunOnce: the child's first result; afterwards SKIPPED (``then_skip``, default) or
    that result again."""

    __slots__ = ("done", "result", "skip")

    def setup(self, outcomes: _OutcomeTable) -> None:
        literal = _bool_literal(self.node.port("then_skip"))
        self.skip = True if literal is None else literal
        self.done = False
        self.result = SUCCESS

    def tick(self, ctx: _Ctx) -> Tick:
        if self.done:
            return SKIPPED if self.skip else self.result
        self.status = RUNNING
        st = yield self.child
        if st in _COMPLETED:
            self.done = True
            self.result = st
            _halt_child(self, 0)
        return st


class _Gate(_Decorator):
    """A decorator whose gate is a script or world state: literal if given, else the outcome
    map (consumed once per evaluation), else ``default``."""

    default = True
    __slots__ = ("gate_count", "gate_values")

    def setup(self, outcomes: _OutcomeTable) -> None:
        literal = self.literal()
        self.gate_values = (literal,) if literal is not None else outcomes.lookup(
            self, (self.default,)
        )
        self.gate_count = 0

    def literal(self) -> bool | None:
        return None

    def gate(self) -> bool:
        value = self.gate_values[min(self.gate_count, len(self.gate_values) - 1)]
        self.gate_count += 1
        return value


class _Precondition(_Gate):
    """Precondition: ``if`` decides once per run of the child; else returns ``else``."""

    __slots__ = ("children_running", "else_status")

    def setup(self, outcomes: _OutcomeTable) -> None:
        super().setup(outcomes)
        self.else_status = _status_port(self.node, "else", FAILURE)
        self.children_running = False

    def literal(self) -> bool | None:
        return _script_literal(self.node.port("if"))

    def tick(self, ctx: _Ctx) -> Tick:
        if not self.children_running:
            self.children_running = self.gate()
        if not self.children_running:
            return self.else_status
        st = yield self.child
        if st in _COMPLETED:
            _halt_child(self, 0)
            self.children_running = False
        return st

    def halt_local(self) -> None:
        pass  # PreconditionNode has no halt(): _children_running survives a halt


class _EntryUpdated(_Gate):
    """SkipUnlessUpdated / WaitValueUpdate: no entry is ever updated here unless the
    outcome map says so; otherwise SKIPPED / RUNNING."""

    default = False
    halt_children = False  # EntryUpdatedDecorator::halt() only forgets the running child
    halt_self = False
    if_not_updated = SKIPPED
    __slots__ = ("executing",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        super().setup(outcomes)
        self.executing = False

    def tick(self, ctx: _Ctx) -> Tick:
        if not self.executing and not self.gate():
            return self.if_not_updated
        st = yield self.child
        self.executing = st is RUNNING
        return st

    def halt_local(self) -> None:
        self.executing = False


class _WaitValueUpdate(_EntryUpdated):
    if_not_updated = RUNNING
    __slots__ = ()


class _BlackboardCheck(_Gate):
    """v3's BlackboardCheckX: ticks the child when ``value_A`` equals ``value_B`` (literals
    compared; blackboard values come from the map, default equal); else
    ``return_on_mismatch`` (default FAILURE)."""

    __slots__ = ("mismatch",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        super().setup(outcomes)
        self.mismatch = _status_port(self.node, "return_on_mismatch", FAILURE)

    def literal(self) -> bool | None:
        a, b = self.node.port("value_A"), self.node.port("value_B")
        if a is None or b is None or _is_bb(a) or _is_bb(b):
            return None
        return _same_value(a.strip(), b.strip())

    def tick(self, ctx: _Ctx) -> Tick:
        if self.status is not RUNNING and not self.gate():
            return self.mismatch
        self.status = RUNNING
        st = yield self.child
        if st in _COMPLETED:
            _halt_child(self, 0)
        return st


class _Delay(_Decorator):
    """Delay: RUNNING on its first tick; by the next root tick the delay is over."""

    __slots__ = ("started", "started_at")

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.started = False
        self.started_at = 0

    def tick(self, ctx: _Ctx) -> Tick:
        if not self.started:
            self.started = True
            self.started_at = ctx.root_tick
            self.status = RUNNING
        if ctx.root_tick <= self.started_at:
            return RUNNING
        st = yield self.child
        if st in _COMPLETED:
            self.started = False
            _halt_child(self, 0)
        return st

    def halt_local(self) -> None:
        self.started = False


class _Timeout(_Decorator):
    """Timeout: time does not pass inside the simulation, so it never fires."""

    __slots__ = ("started",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.started = False

    def tick(self, ctx: _Ctx) -> Tick:
        if not self.started:
            self.started = True
            self.status = RUNNING
        st = yield self.child
        if st in _COMPLETED:
            self.started = False
            _halt_child(self, 0)
        return st

    def halt_local(self) -> None:
        self.started = False


class _Loop(_Decorator):
    """LoopInt/LoopDouble/LoopString/LoopBool over a literal ``queue`` ("1;2;3"); a
    blackboard queue is empty here. RUNNING after each element, ``if_empty`` at the end."""

    __slots__ = ("child_running", "if_empty", "queue", "remaining")

    def setup(self, outcomes: _OutcomeTable) -> None:
        raw = self.node.port("queue")
        self.queue = 0 if raw is None or _is_bb(raw) else len(raw.split(";"))
        self.remaining = 0
        self.child_running = False
        self.if_empty = _status_port(self.node, "if_empty", SUCCESS)

    def tick(self, ctx: _Ctx) -> Tick:
        popped = False
        if self.status is IDLE:
            self.child_running = False
            self.remaining = self.queue
        if not self.child_running and self.remaining > 0:
            self.remaining -= 1
            popped = True
        if not popped and not self.child_running:
            return self.if_empty
        if self.status is IDLE:
            self.status = RUNNING
        st = yield self.child
        self.child_running = st is RUNNING
        if st in _COMPLETED:
            _halt_child(self, 0)
        return FAILURE if st is FAILURE else RUNNING


class _Throttle(_Decorator):
    """Nav2 RateController / SpeedController / DistanceController / GoalUpdatedController:
    the child is ticked when the decorator starts (IDLE) or while the child runs; with time
    frozen and the robot still, never again until the decorator is reset."""

    pass_skipped = False
    __slots__ = ("first",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.first = False

    def tick(self, ctx: _Ctx) -> Tick:
        if self.status in (IDLE, SKIPPED):
            self.first = True
        self.status = RUNNING
        if self.first or self.child.status is RUNNING:
            self.first = False
            st = yield self.child
            if st is RUNNING or (st is SKIPPED and self.pass_skipped):
                return st
            return SUCCESS if st is SUCCESS else FAILURE
        return RUNNING


class _DistanceController(_Throttle):
    pass_skipped = True
    __slots__ = ()


class _GoalUpdater(_Decorator):
    """Nav2 GoalUpdater: passes the child's status through."""

    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        return (yield self.child)


class _SingleTrigger(_Decorator):
    """Nav2 SingleTrigger: the child once per activation, then FAILURE."""

    __slots__ = ("first",)

    def setup(self, outcomes: _OutcomeTable) -> None:
        self.first = True

    def tick(self, ctx: _Ctx) -> Tick:
        if self.status in (IDLE, SKIPPED):
            self.first = True
        self.status = RUNNING
        if self.first:
            st = yield self.child
            if st in _COMPLETED:
                self.first = False
            return st
        return FAILURE


class _PathLongerOnApproach(_Gate):
    """Nav2 PathLongerOnApproach: the path never changes here, so SUCCESS without ticking
    the child, unless the outcome map opens the gate (then the child's status)."""

    default = False
    __slots__ = ()

    def tick(self, ctx: _Ctx) -> Tick:
        self.status = RUNNING
        if not self.gate():
            return SUCCESS
        st = yield self.child
        if st is SKIPPED:
            return FAILURE
        return st


# --------------------------------------------------------------------------- dispatch

_FIXED_LEAVES = {
    "AlwaysSuccess": SUCCESS,
    "AlwaysFailure": FAILURE,
    "SetBlackboard": SUCCESS,
    "UnsetBlackboard": SUCCESS,
    "Script": SUCCESS,
}
_LEAVES: dict[str, type[_Leaf]] = {
    "ScriptCondition": _ScriptCondition,
    "WasEntryUpdated": _WasEntryUpdated,
    "Sleep": _Sleep,
}
# ID -> (class, allowed child counts or None for any number >= 1)
_CONTROLS: dict[str, tuple[type[_Sim], Iterable[int] | None]] = {
    "Sequence": (_Sequence, None),
    "AsyncSequence": (_AsyncSequence, None),
    "SequenceWithMemory": (_SequenceWithMemory, None),
    "ReactiveSequence": (_Reactive, None),
    "Fallback": (_Fallback, None),
    "FallbackStar": (_Fallback, None),
    "AsyncFallback": (_AsyncFallback, None),
    "ReactiveFallback": (_ReactiveFallback, None),
    "Parallel": (_Parallel, None),
    "ParallelAll": (_ParallelAll, None),
    "IfThenElse": (_IfThenElse, (2, 3)),
    "WhileDoElse": (_WhileDoElse, (2, 3)),
    **{f"Switch{k}": (_Switch, (k + 1,)) for k in range(2, 7)},
    "TryCatch": (_TryCatch, range(2, 1 << 30)),
    "PipelineSequence": (_PipelineSequence, None),
    "RecoveryNode": (_RecoveryNode, (2,)),
    "RoundRobin": (_RoundRobin, None),
}
_BY_KIND: dict[Kind, type[_Sim]] = {
    Kind.SEQUENCE: _Sequence,
    Kind.CONTROL: _Sequence,
    Kind.FALLBACK: _Fallback,
    Kind.PARALLEL: _Parallel,
}
_DECORATORS: dict[str, type[_Decorator]] = {
    "Inverter": _Inverter,
    "ForceSuccess": _Force,
    "ForceFailure": _ForceFailure,
    "Repeat": _Repeat,
    "RetryUntilSuccessful": _Retry,
    "KeepRunningUntilFailure": _KeepRunningUntilFailure,
    "RunOnce": _RunOnce,
    "Precondition": _Precondition,
    "SkipUnlessUpdated": _EntryUpdated,
    "WaitValueUpdate": _WaitValueUpdate,
    "Delay": _Delay,
    "Timeout": _Timeout,
    "LoopInt": _Loop,
    "LoopDouble": _Loop,
    "LoopString": _Loop,
    "LoopBool": _Loop,
    "BlackboardCheckInt": _BlackboardCheck,
    "BlackboardCheckDouble": _BlackboardCheck,
    "BlackboardCheckString": _BlackboardCheck,
    "BlackboardCheckBool": _BlackboardCheck,
    "RateController": _Throttle,
    "SpeedController": _Throttle,
    "GoalUpdatedController": _Throttle,
    "DistanceController": _DistanceController,
    "GoalUpdater": _GoalUpdater,
    "SingleTrigger": _SingleTrigger,
    "PathLongerOnApproach": _PathLongerOnApproach,
}


def _make(node: Node, path: Path) -> _Sim:
    """The simulation object for one node (children attached by the caller)."""
    cid = canonical_id(node.id)
    kind = node.kind
    if kind.is_leaf_kind:
        if cid in _FIXED_LEAVES:
            return _Fixed(node, path, _FIXED_LEAVES[cid])
        return _LEAVES.get(cid, _Leaf)(node, path)
    if kind is Kind.SUBTREE:
        return _Decorator(node, path) if node.children else _Leaf(node, path)
    if not node.children:
        return _Const(node, path, FAILURE if kind is Kind.FALLBACK else SUCCESS)
    if kind is Kind.DECORATOR:
        return _DECORATORS.get(cid, _Decorator)(node, path)
    entry = _CONTROLS.get(cid)
    if entry is not None and (entry[1] is None or len(node.children) in entry[1]):
        return entry[0](node, path)
    return _BY_KIND.get(kind, _Sequence)(node, path)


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


# --------------------------------------------------------------------------- the public API


def _build(root: Node, outcomes: _OutcomeTable) -> _Sim:
    top = _make(root, ())
    stack = [top]
    order: list[_Sim] = []
    while stack:
        sim = stack.pop()
        order.append(sim)
        if sim.leaf:
            continue
        for i, child in enumerate(sim.node.children):
            made = _make(child, (*sim.path, i))
            sim.children.append(made)
            stack.append(made)
    for sim in order:
        sim.setup(outcomes)
    return top


def run(
    tree_or_node: Tree | Node,
    outcomes: Outcomes | None = None,
    *,
    max_ticks: int = DEFAULT_MAX_TICKS,
    max_leaf_ticks: int = DEFAULT_MAX_LEAF_TICKS,
) -> Execution:
    """Run a tree as ``tickWhileRunning()`` would, with synchronous leaves.

    Args:
        tree_or_node: a tree, or a node taken as the top node.
        outcomes: per-leaf results. A key is a leaf's path (``"0/2"``, ``""`` for a top
            leaf), else its ``name``, else its ID as written, else its canonical v4 ID (first
            match wins). A value is a bool, or a sequence of bools consumed one per tick of
            that leaf (each leaf has its own count), the last one repeated. Keys that match
            no node are ignored. Leaves not listed succeed. The same keys open the gates of
            ``Precondition`` (``if``), ``ScriptCondition`` (``code``) and the other
            blackboard-dependent nodes described in ``docs/ticking.md``.
        max_ticks: most root ticks.
        max_leaf_ticks: most leaf executions.

    Returns:
        The final status, the executed leaves in order, the number of root ticks, and
        whether a bound cut the run (then the status is ``RUNNING``).

    Raises:
        OutcomeError: a malformed outcome map.
    """
    root = tree_or_node.root if isinstance(tree_or_node, Tree) else tree_or_node
    if not isinstance(root, Node):
        raise TypeError(f"run() takes a Tree or a Node, not {type(tree_or_node).__name__}")
    if max_ticks < 1 or max_leaf_ticks < 0:
        raise ValueError("max_ticks must be >= 1 and max_leaf_ticks >= 0")
    top = _build(root, _OutcomeTable(outcomes))
    ctx = _Ctx(max_ticks, max_leaf_ticks)
    status = IDLE
    limit: str | None = None
    try:
        while True:
            if ctx.root_tick >= max_ticks:
                limit = "max_ticks"
                break
            ctx.root_tick += 1
            status = ctx.execute(top)
            if status in _COMPLETED:
                top.status = IDLE  # rootNode()->resetStatus()
            if status is not RUNNING:
                break
    except _Budget as hit:
        limit = str(hit)
    if limit is not None:
        return Execution(Status.RUNNING, tuple(ctx.executed), ctx.root_tick, True, limit)
    return Execution(_PUBLIC[status], tuple(ctx.executed), ctx.root_tick, False)


def executed_actions(
    tree_or_node: Tree | Node,
    outcomes: Outcomes | None = None,
    *,
    max_ticks: int = DEFAULT_MAX_TICKS,
    max_leaf_ticks: int = DEFAULT_MAX_LEAF_TICKS,
) -> list[Node]:
    """The Action nodes executed by :func:`run`, in tick order (what Alg. 2 collects).

    Only ``Kind.ACTION`` leaves are kept (built-in actions such as ``SetBlackboard``
    included; conditions and unresolved sub-tree references left out).
    """
    root = tree_or_node.root if isinstance(tree_or_node, Tree) else tree_or_node
    execution = run(root, outcomes, max_ticks=max_ticks, max_leaf_ticks=max_leaf_ticks)
    out: list[Node] = []
    for path in execution.executed:
        node = root
        for i in path:
            node = node.children[i]
        if node.kind is Kind.ACTION:
            out.append(node)
    return out
