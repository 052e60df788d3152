"""The node factory: which simulation class each node ID and kind gets."""

from __future__ import annotations

from collections.abc import Iterable

from taskkb.catalog import canonical_id
from taskkb.ticking.controls import (
    _AsyncFallback,
    _AsyncSequence,
    _Fallback,
    _IfThenElse,
    _Parallel,
    _ParallelAll,
    _PipelineSequence,
    _Reactive,
    _ReactiveFallback,
    _RecoveryNode,
    _RoundRobin,
    _Sequence,
    _SequenceWithMemory,
    _Switch,
    _TryCatch,
    _WhileDoElse,
)
from taskkb.ticking.core import FAILURE, SUCCESS, _Sim
from taskkb.ticking.decorators import (
    _BlackboardCheck,
    _Decorator,
    _Delay,
    _DistanceController,
    _EntryUpdated,
    _Force,
    _ForceFailure,
    _GoalUpdater,
    _Inverter,
    _KeepRunningUntilFailure,
    _Loop,
    _PathLongerOnApproach,
    _Precondition,
    _Repeat,
    _Retry,
    _RunOnce,
    _SingleTrigger,
    _Throttle,
    _Timeout,
    _WaitValueUpdate,
)
from taskkb.ticking.leaves import (
    _Const,
    _Fixed,
    _Leaf,
    _ScriptCondition,
    _Sleep,
    _WasEntryUpdated,
)
from taskkb.tree import Kind, Node, Path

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
