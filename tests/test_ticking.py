"""The tick simulator on its own: the API, the outcome map, the bounds, and the node types
BehaviorTree.CPP cannot check (Nav2's, unknown ones). Every expected trace below is worked
out by hand from the node's documented (BehaviorTree.CPP / Nav2 source) semantics; the
differential test against BehaviorTree.CPP itself is tests/test_ticking_btcpp.py."""

from __future__ import annotations

import pytest

from taskkb.errors import TaskKBError
from taskkb.ticking import Execution, OutcomeError, Status, executed_actions, run
from taskkb.tree import Kind, Node, Tree


def act(name: str, node_id: str = "Act", **ports: str) -> Node:
    return Node(Kind.ACTION, node_id, name, ports)


def cond(name: str, node_id: str = "Check", **ports: str) -> Node:
    return Node(Kind.CONDITION, node_id, name, ports)


def ctl(node_id: str, *children: Node, kind: Kind = Kind.SEQUENCE, name: str | None = None,
        **ports: str) -> Node:
    return Node(kind, node_id, name, ports, children)


def dec(node_id: str, child: Node, name: str | None = None, **ports: str) -> Node:
    return Node(Kind.DECORATOR, node_id, name, ports, (child,))


def names(root: Node, outcomes: dict | None = None, **kw: int) -> tuple[str, list[str], int]:
    """Status, the names (or IDs) of the executed leaves, root ticks."""
    result = run(root, outcomes, **kw)
    out = []
    for path in result.executed:
        node = root
        for i in path:
            node = node.children[i]
        out.append(node.name or node.id)
    return result.status.value, out, result.ticks


A, B, C, D = act("a"), act("b"), act("c"), act("d")
K = cond("k")


# --------------------------------------------------------------------------- API


def test_sequence_stops_at_the_first_failure() -> None:
    result = run(ctl("Sequence", A, B, C), {"b": False})
    assert result == Execution(Status.FAILURE, ((0,), (1,)), 1, False)


def test_tree_and_node_give_the_same_run_with_paths_from_the_top() -> None:
    root = ctl("Fallback", ctl("Sequence", A, B), C, kind=Kind.FALLBACK)
    by_tree = run(Tree("T", root), {"b": False})
    assert by_tree == run(root, {"b": False})
    assert by_tree.executed == ((0, 0), (0, 1), (1,))
    assert by_tree.status is Status.SUCCESS


def test_everything_succeeds_by_default() -> None:
    assert names(ctl("Sequence", A, K, B)) == ("SUCCESS", ["a", "k", "b"], 1)


def test_outcome_keys_path_then_name_then_id() -> None:
    root = ctl("Sequence", A, act("move", "MoveBase"))
    assert names(root, {"MoveBase": False})[0] == "FAILURE"
    assert names(root, {"MoveBase": False, "move": True})[0] == "SUCCESS"  # name beats ID
    assert names(root, {"1": False, "move": True})[0] == "FAILURE"  # path beats name
    assert names(root, {"0/1": False, "nothing": False})[0] == "SUCCESS"  # unmatched ignored


def test_a_top_leaf_is_keyed_by_the_empty_path() -> None:
    assert run(A, {"": False}).status is Status.FAILURE
    assert run(A).executed == ((),)


def test_sequences_are_consumed_per_leaf_and_the_last_value_repeats() -> None:
    # both leaves match the ID key, each with its own count: a T, b T | a F -> stop
    root = dec("Repeat", ctl("Sequence", A, B), num_cycles="3")
    assert names(root, {"Act": [True, False]})[:2] == ("FAILURE", ["a", "b", "a"])
    # F, F, T, T, ... : the third attempt succeeds; Retry yields RUNNING between attempts
    retry = dec("RetryUntilSuccessful", A, num_attempts="5")
    assert names(retry, {"a": [False, False, True]}) == ("SUCCESS", ["a", "a", "a"], 3)
    assert names(retry, {"a": (False,)}) == ("FAILURE", ["a"] * 5, 5)


@pytest.mark.parametrize(
    "outcomes",
    [{"a": "yes"}, {"a": []}, {"a": [True, 1]}, {"a": None}, {1: True}, [("a", True)]],
)
def test_a_malformed_outcome_map_is_a_user_error(outcomes: object) -> None:
    with pytest.raises(OutcomeError) as info:
        run(A, outcomes)  # type: ignore[arg-type]
    assert isinstance(info.value, TaskKBError)
    assert "\n" not in str(info.value)


def test_run_rejects_what_is_not_a_tree() -> None:
    with pytest.raises(TypeError):
        run("Sequence")  # type: ignore[arg-type]


def test_executed_actions_keeps_only_actions_in_tick_order() -> None:
    root = ctl("ReactiveSequence", K, ctl("SequenceWithMemory", A, B))
    got = executed_actions(Tree("T", root))
    assert got == [A, B]
    assert executed_actions(root, {"k": False}) == []


# --------------------------------------------------------------------------- bounds


def test_an_endless_loop_is_cut_by_the_tick_budget() -> None:
    result = run(dec("KeepRunningUntilFailure", A), max_ticks=50)
    assert result.truncated and result.limit == "max_ticks"
    assert result.status is Status.RUNNING
    assert result.ticks == 50 and len(result.executed) == 50


def test_the_leaf_budget_cuts_too() -> None:
    result = run(dec("Repeat", A, num_cycles="-1"), max_leaf_ticks=7)
    assert result.truncated and result.limit == "max_leaf_ticks"
    assert len(result.executed) == 7


def test_a_loop_ended_by_an_outcome_is_not_truncated() -> None:
    result = run(dec("KeepRunningUntilFailure", ctl("Sequence", A, B)), {"b": [True, False]})
    assert not result.truncated
    assert result.status is Status.FAILURE
    assert result.ticks == 2 and len(result.executed) == 4


def test_a_very_deep_tree_runs_without_recursion() -> None:
    node = act("bottom")
    for i in range(3000):
        node = dec("ForceSuccess", node) if i % 2 else ctl("Sequence", node)
    result = run(node, {"bottom": False})
    assert result.status is Status.SUCCESS
    assert result.executed == ((0,) * 3000,)


# --------------------------------------------------------------------------- BT.CPP nodes


def test_reactive_sequence_reticks_its_condition_between_memory_steps() -> None:
    root = ctl("ReactiveSequence", K, ctl("SequenceWithMemory", A, B))
    assert names(root) == ("SUCCESS", ["k", "a", "k", "b"], 2)
    assert names(root, {"k": [True, False]}) == ("FAILURE", ["k", "a", "k"], 2)


def test_sequence_with_memory_resumes_where_it_failed() -> None:
    root = dec("RetryUntilSuccessful", ctl("SequenceWithMemory", A, B, C), num_attempts="3")
    assert names(root, {"b": [False, True]})[:2] == ("SUCCESS", ["a", "b", "b", "c"])


def test_reactive_fallback() -> None:
    root = ctl("ReactiveFallback", K, ctl("SequenceWithMemory", A, B), kind=Kind.FALLBACK)
    assert names(root) == ("SUCCESS", ["k"], 1)
    assert names(root, {"k": False}) == ("SUCCESS", ["k", "a", "k", "b"], 2)


def test_parallel_thresholds() -> None:
    # default: all must succeed, one failure fails -- and success is out of reach at once
    assert names(ctl("Parallel", A, B, C, kind=Kind.PARALLEL), {"b": False})[:2] == (
        "FAILURE", ["a", "b"])
    one = ctl("Parallel", A, B, kind=Kind.PARALLEL, success_count="1")
    assert names(one)[:2] == ("SUCCESS", ["a"])
    # v3 threshold=2 of 3: one failure is fine (it fails at 3 - 2 + 1 = 2 failures)
    v3 = ctl("Parallel", A, B, C, kind=Kind.PARALLEL, threshold="2")
    assert names(v3, {"a": False})[:2] == ("SUCCESS", ["a", "b", "c"])
    assert names(v3, {"a": False, "b": False})[:2] == ("FAILURE", ["a", "b"])


def test_parallel_all_runs_everything() -> None:
    root = ctl("ParallelAll", A, B, C, kind=Kind.PARALLEL, max_failures="2")
    assert names(root, {"a": False})[:2] == ("SUCCESS", ["a", "b", "c"])
    assert names(root, {"a": False, "c": False})[:2] == ("FAILURE", ["a", "b", "c"])


def test_if_then_else_and_while_do_else() -> None:
    ite = ctl("IfThenElse", K, A, B, kind=Kind.CONTROL)
    assert names(ite)[:2] == ("SUCCESS", ["k", "a"])
    assert names(ite, {"k": False, "b": False})[:2] == ("FAILURE", ["k", "b"])
    wde = ctl("WhileDoElse", K, ctl("SequenceWithMemory", A, B), C, kind=Kind.CONTROL)
    # the condition is checked on every tick; when it turns false the else branch runs
    assert names(wde, {"k": [True, False]})[:2] == ("SUCCESS", ["k", "a", "k", "c"])


def test_decorators_of_the_result() -> None:
    root = ctl("Sequence", dec("Inverter", K), dec("ForceSuccess", A), dec("ForceFailure", B))
    assert names(root, {"k": False, "a": False})[:2] == ("FAILURE", ["k", "a", "b"])


def test_repeat_yields_between_iterations() -> None:
    root = ctl("ReactiveSequence", K, dec("Repeat", A, num_cycles="3"))
    assert names(root) == ("SUCCESS", ["k", "a", "k", "a", "k", "a"], 3)


def test_run_once_skips_afterwards() -> None:
    root = dec("Repeat", ctl("Sequence", dec("RunOnce", A), B), num_cycles="3")
    assert names(root)[:2] == ("SUCCESS", ["a", "b", "b", "b"])


def test_delay_costs_one_root_tick() -> None:
    root = ctl("ReactiveSequence", K, dec("Delay", A, delay_msec="5000"))
    assert names(root) == ("SUCCESS", ["k", "k", "a"], 2)


def test_timeout_and_subtree_pass_through() -> None:
    body = ctl("Sequence", A, B)
    root = ctl("Sequence", dec("Timeout", Node(Kind.SUBTREE, "Body", None, (), (body,)),
                                msec="1"), C)
    result = run(root, {"b": False})
    assert result.status is Status.FAILURE
    assert result.executed == ((0, 0, 0, 0), (0, 0, 0, 1))


def test_an_unresolved_subtree_is_an_action_like_leaf() -> None:
    missing = Node(Kind.SUBTREE, "Missing")
    root = ctl("Sequence", missing, A)
    assert names(root)[:2] == ("SUCCESS", ["Missing", "a"])
    assert names(root, {"Missing": False})[:2] == ("FAILURE", ["Missing"])
    assert executed_actions(root) == [A]


def test_precondition_literal_and_scripted_by_the_map() -> None:
    guard = dec("Precondition", A, name="guard", **{"if": "battery_ok"})
    assert names(guard)[:2] == ("SUCCESS", ["a"])  # unknown script: true unless told
    assert names(guard, {"guard": False})[:2] == ("FAILURE", [])
    literal = dec("Precondition", A, name="guard", **{"if": "false", "else": "SUCCESS"})
    assert names(literal, {"guard": True})[:2] == ("SUCCESS", [])  # a literal wins


def test_all_children_skipped_makes_the_run_skipped() -> None:
    root = ctl("Sequence", dec("Precondition", A, **{"if": "false", "else": "SKIPPED"}))
    assert run(root).status is Status.SKIPPED
    skip_leaf = ctl("Sequence", act("a", _skipIf="true"), B)
    assert names(skip_leaf)[:2] == ("SUCCESS", ["b"])


def test_built_in_leaves_ignore_the_map() -> None:
    root = ctl("Fallback", Node(Kind.ACTION, "AlwaysFailure"),
               ctl("Sequence", Node(Kind.ACTION, "SetBlackboard", None,
                                    {"value": "1", "output_key": "x"}),
                   Node(Kind.ACTION, "Script", None, {"code": "x := 2"}), A),
               kind=Kind.FALLBACK)
    status, leaves, _ = names(root, {"AlwaysFailure": True, "Script": False})
    assert (status, leaves) == ("SUCCESS", ["AlwaysFailure", "SetBlackboard", "Script", "a"])
    assert executed_actions(root) == [root.children[0], *root.children[1].children]


def test_sleep_runs_one_extra_tick_and_is_listed_once() -> None:
    root = ctl("Sequence", Node(Kind.ACTION, "Sleep", None, {"msec": "100"}), A)
    assert names(root) == ("SUCCESS", ["Sleep", "a"], 2)


def test_switch_on_a_literal_and_on_an_unset_entry() -> None:
    sw = ctl("Switch2", A, B, C, kind=Kind.CONTROL, variable="2", case_1="1", case_2="2.0")
    assert names(sw)[:2] == ("SUCCESS", ["b"])
    bb = ctl("Switch2", A, B, C, kind=Kind.CONTROL, variable="{mode}", case_1="1", case_2="2")
    assert names(bb)[:2] == ("SUCCESS", ["c"])


def test_loop_over_a_literal_queue() -> None:
    assert names(dec("LoopInt", A, queue="1;2;3")) == ("SUCCESS", ["a", "a", "a"], 4)
    assert names(dec("LoopInt", A, queue="{q}"))[:2] == ("SUCCESS", [])


def test_try_catch() -> None:
    root = ctl("TryCatch", A, B, act("cleanup"), kind=Kind.CONTROL)
    assert names(root, {"b": False})[:2] == ("FAILURE", ["a", "b", "cleanup"])
    assert names(root)[:2] == ("SUCCESS", ["a", "b"])


def test_v3_aliases_run_as_their_v4_nodes() -> None:
    star = ctl("SequenceStar", A, B)
    retry = dec("RetryUntilSuccesful", star, num_attempts="2")
    assert names(retry, {"b": [False, True]})[:2] == ("SUCCESS", ["a", "b", "b"])


# --------------------------------------------------------------------------- not BT.CPP's


def test_unknown_controls_tick_like_a_sequence() -> None:
    root = ctl("MyPlanner", A, B, C, kind=Kind.CONTROL)
    assert names(root, {"b": False})[:2] == ("FAILURE", ["a", "b"])


def test_unknown_decorators_pass_the_status_through() -> None:
    assert names(dec("MyDecorator", A), {"a": False})[:2] == ("FAILURE", ["a"])
    assert names(dec("MyDecorator", A))[:2] == ("SUCCESS", ["a"])


def test_childless_controls_and_decorators_tick_nothing() -> None:
    assert names(ctl("Sequence")) == ("SUCCESS", [], 1)
    assert names(ctl("Fallback", kind=Kind.FALLBACK)) == ("FAILURE", [], 1)
    assert names(Node(Kind.DECORATOR, "Inverter")) == ("SUCCESS", [], 1)


def test_malformed_if_then_else_falls_back_to_sequence() -> None:
    root = ctl("IfThenElse", A, B, C, D, kind=Kind.CONTROL)
    assert names(root, {"c": False})[:2] == ("FAILURE", ["a", "b", "c"])


def test_nav2_pipeline_sequence_reticks_earlier_children() -> None:
    root = ctl("PipelineSequence", A, ctl("SequenceWithMemory", B, C))
    assert names(root) == ("SUCCESS", ["a", "b", "a", "c"], 2)


def test_nav2_rate_controller_does_not_retick_its_child_in_frozen_time() -> None:
    root = ctl("PipelineSequence", dec("RateController", A, hz="1.0"),
               ctl("SequenceWithMemory", B, C))
    assert names(root) == ("SUCCESS", ["a", "b", "c"], 2)


def test_nav2_recovery_node() -> None:
    root = ctl("RecoveryNode", A, act("fix"), kind=Kind.FALLBACK, number_of_retries="2")
    assert names(root, {"a": [False, False, True]})[:2] == (
        "SUCCESS", ["a", "fix", "a", "fix", "a"])
    assert names(root, {"a": False})[:2] == ("FAILURE", ["a", "fix", "a", "fix", "a"])
    assert names(root, {"a": False, "fix": False})[:2] == ("FAILURE", ["a", "fix"])


def test_nav2_round_robin_remembers_its_place_across_runs() -> None:
    root = dec("Repeat", ctl("RoundRobin", A, B, C, kind=Kind.FALLBACK), num_cycles="3")
    assert names(root)[:2] == ("SUCCESS", ["a", "b", "c"])
    assert names(ctl("RoundRobin", A, B, kind=Kind.FALLBACK), {"a": False})[:2] == (
        "SUCCESS", ["a", "b"])


def test_nav2_single_trigger_fails_while_still_active() -> None:
    root = ctl("PipelineSequence", dec("SingleTrigger", A), ctl("SequenceWithMemory", B, C))
    assert names(root)[:2] == ("FAILURE", ["a", "b"])


def test_nav2_path_longer_on_approach_is_closed_unless_told() -> None:
    root = ctl("Sequence", dec("PathLongerOnApproach", A, name="longer"), B)
    assert names(root)[:2] == ("SUCCESS", ["b"])
    assert names(root, {"longer": True})[:2] == ("SUCCESS", ["a", "b"])
