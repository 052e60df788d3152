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

The package: ``core`` (statuses, the run context, halting, pre-conditions, port parsing,
the node base class, the outcome table), ``leaves``, ``controls``, ``decorators`` and
``dispatch`` (the node factory); :func:`run` and :func:`executed_actions` are here.
"""

from __future__ import annotations

from taskkb.ticking.core import (
    _COMPLETED,
    _PUBLIC,
    DEFAULT_MAX_LEAF_TICKS,
    DEFAULT_MAX_TICKS,
    IDLE,
    RUNNING,
    Execution,
    OutcomeError,
    Outcomes,
    Status,
    _Budget,
    _Ctx,
    _OutcomeTable,
    _Sim,
)
from taskkb.ticking.dispatch import _make
from taskkb.tree import Kind, Node, Tree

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
