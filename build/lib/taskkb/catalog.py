"""The vocabulary of node IDs that taskkb knows: BehaviorTree.CPP's built-ins (v4 names and
the v3 spellings still found in the wild) and Nav2's custom control, decorator and condition
nodes.

Readers use it to classify a tag; the tick simulator uses the canonical v4 ID to pick the
semantics. An ID absent from here is classified by the file's ``<TreeNodesModel>``, else by
shape (children: control; leaf: action).
"""

from __future__ import annotations

from dataclasses import dataclass

from taskkb.tree import Kind


@dataclass(frozen=True, slots=True)
class NodeType:
    """How a known ID behaves: its kind and the canonical BehaviorTree.CPP v4 ID."""

    kind: Kind
    canonical: str
    builtin: bool  # registered by BehaviorTree.CPP v4's own factory


def _entries(kind: Kind, builtin: bool, *names: str) -> dict[str, NodeType]:
    return {n: NodeType(kind, n, builtin) for n in names}


# BehaviorTree.CPP 4.x, as registered by BehaviorTreeFactory's constructor.
_BTCPP_V4: dict[str, NodeType] = {
    **_entries(Kind.SEQUENCE, True, "Sequence", "SequenceWithMemory", "ReactiveSequence",
               "AsyncSequence"),
    **_entries(Kind.FALLBACK, True, "Fallback", "ReactiveFallback", "AsyncFallback"),
    **_entries(Kind.PARALLEL, True, "Parallel", "ParallelAll"),
    **_entries(Kind.CONTROL, True, "IfThenElse", "WhileDoElse", "Switch2", "Switch3", "Switch4",
               "Switch5", "Switch6", "TryCatch"),
    **_entries(Kind.DECORATOR, True, "Inverter", "RetryUntilSuccessful",
               "KeepRunningUntilFailure", "Repeat", "Timeout", "Delay", "ForceSuccess",
               "ForceFailure", "RunOnce", "Precondition", "SkipUnlessUpdated",
               "WaitValueUpdate", "LoopInt", "LoopDouble", "LoopString", "LoopBool"),
    **_entries(Kind.ACTION, True, "AlwaysSuccess", "AlwaysFailure", "SetBlackboard",
               "UnsetBlackboard", "Sleep", "Script"),
    **_entries(Kind.CONDITION, True, "ScriptCondition", "WasEntryUpdated"),
    **_entries(Kind.SUBTREE, True, "SubTree"),
}

# v3 spellings and other aliases, mapped to the v4 ID that has the same semantics.
_ALIASES: dict[str, str] = {
    "SequenceStar": "SequenceWithMemory",
    "RetryUntilSuccesful": "RetryUntilSuccessful",
    "SubTreePlus": "SubTree",
}

# v3-only built-ins that v4 dropped; still classified, but not loadable by BT.CPP v4.
_BTCPP_V3_ONLY: dict[str, NodeType] = {
    **_entries(Kind.FALLBACK, False, "FallbackStar"),
    **_entries(Kind.CONTROL, False, "ManualSelector"),
    **_entries(Kind.DECORATOR, False, "BlackboardCheckInt", "BlackboardCheckDouble",
               "BlackboardCheckString", "BlackboardCheckBool", "ConsumeQueue"),
}

# Nav2's own nodes (nav2_behavior_tree), whose kind is not evident from their shape.
_NAV2: dict[str, NodeType] = {
    **_entries(Kind.SEQUENCE, False, "PipelineSequence"),
    **_entries(Kind.FALLBACK, False, "RecoveryNode", "RoundRobin"),
    **_entries(Kind.DECORATOR, False, "RateController", "DistanceController",
               "SpeedController", "GoalUpdater", "SingleTrigger", "PathLongerOnApproach",
               "GoalUpdatedController"),
    **_entries(Kind.CONDITION, False, "GoalReached", "GoalUpdated", "GlobalUpdatedGoal",
               "IsStuck", "TransformAvailable", "InitialPoseReceived", "IsBatteryLow",
               "IsBatteryCharging", "DistanceTraveled", "TimeExpired", "PathExpiringTimer",
               "IsPathValid", "AreErrorCodesPresent", "WouldAControllerRecoveryHelp",
               "WouldAPlannerRecoveryHelp", "WouldASmootherRecoveryHelp", "ArePosesNear"),
}

KNOWN: dict[str, NodeType] = {**_NAV2, **_BTCPP_V3_ONLY, **_BTCPP_V4}
for _alias, _target in _ALIASES.items():
    KNOWN[_alias] = _BTCPP_V4[_target]

# Tags that are file structure, not nodes.
STRUCTURAL_TAGS = frozenset({"root", "BehaviorTree", "TreeNodesModel", "include"})
# Explicit-form tags of BehaviorTree.CPP: <Action ID="X"/>, <Control ID="Sequence">, ...
EXPLICIT_TAGS: dict[str, Kind | None] = {
    "Action": Kind.ACTION,
    "Condition": Kind.CONDITION,
    "Control": None,  # kind from the ID when known, else CONTROL
    "Decorator": Kind.DECORATOR,
    "SubTree": Kind.SUBTREE,
    "SubTreePlus": Kind.SUBTREE,
}


def lookup(node_id: str) -> NodeType | None:
    """The known type of an ID (v4 name, v3 spelling or Nav2 node), or ``None``."""
    return KNOWN.get(node_id)


def canonical_id(node_id: str) -> str:
    """The BehaviorTree.CPP v4 ID for an alias (``SequenceStar`` -> ``SequenceWithMemory``)."""
    known = KNOWN.get(node_id)
    return known.canonical if known else node_id


def is_btcpp_builtin(node_id: str) -> bool:
    """True when BehaviorTree.CPP v4's factory itself registers this ID (or its alias)."""
    known = KNOWN.get(node_id)
    return bool(known and known.builtin)
