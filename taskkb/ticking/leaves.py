"""Leaves: actions and conditions (the outcome map decides), built-in leaves, and childless
controls and decorators."""

from __future__ import annotations

from taskkb.ticking.core import (
    _S,
    FAILURE,
    RUNNING,
    SUCCESS,
    _Ctx,
    _int_port,
    _OutcomeTable,
    _script_literal,
    _Sim,
)
from taskkb.tree import Node, Path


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
