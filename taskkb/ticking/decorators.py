"""Decorators: BehaviorTree.CPP's (inverters, repeats, gates, timers, loops) and Nav2's."""

from __future__ import annotations

from taskkb.ticking.core import (
    _COMPLETED,
    FAILURE,
    IDLE,
    RUNNING,
    SKIPPED,
    SUCCESS,
    Tick,
    _bool_literal,
    _Ctx,
    _halt_child,
    _int_port,
    _is_bb,
    _OutcomeTable,
    _same_value,
    _script_literal,
    _Sim,
    _status_port,
)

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
