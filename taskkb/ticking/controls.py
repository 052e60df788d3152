"""Control nodes: sequences, fallbacks, reactive, parallel, if/while, switch, try/catch and
Nav2's pipeline, recovery and round robin."""

from __future__ import annotations

from taskkb.ticking.core import (
    FAILURE,
    IDLE,
    RUNNING,
    SKIPPED,
    SUCCESS,
    Tick,
    _Ctx,
    _first_port,
    _halt_child,
    _halt_node,
    _int_port,
    _is_bb,
    _OutcomeTable,
    _reset_children,
    _same_value,
    _Sim,
)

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
