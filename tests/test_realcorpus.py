"""Real-corpus evaluation: labels from file names, leave-one-out measures, the docs section.

The synthetic corpora are written here into tmp_path; expected numbers are worked out by
hand (in the comments) or by a brute-force loop independent of the module.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from taskkb.experiments.realcorpus import (
    SECTION,
    evaluate_real_corpora,
    load_ghzouli,
    render_section,
    repo_of,
    retrieval_scores,
    separation_scores,
    task_label,
    write_section,
)
from taskkb.methods.word import WordMethod
from taskkb.tree import Kind, Node, Tree

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"


def xml(*actions: str, tree_id: str = "Main") -> str:
    body = "".join(f"<{a}/>" for a in actions)
    return (f'<root main_tree_to_execute="{tree_id}"><BehaviorTree ID="{tree_id}">'
            f"<Sequence>{body}</Sequence></BehaviorTree></root>")


# Three repositories with disjoint vocabularies; every tree of a repository shares a word
# with every other tree of it (weld / onion / box).
WELD = [("WeldSeam", "GrindSurface"), ("WeldSeam", "CoolTorch"), ("WeldJoint", "InspectSeam")]
COOK = [("ChopOnion", "StirPot"), ("FryOnion", "StirPot"), ("ChopOnion", "BoilWater")]
PACK = [("WrapBox", "TapeBox"), ("LabelBox", "WrapFilm"), ("FoldBox", "TapeSeal"),
        ("StackBox", "LabelCrate"), ("SealBox", "WrapPallet"), ("BoxLid", "PressLid")]


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    ghz = tmp_path / "ghzouli-btcpp"
    ghz.mkdir()
    for i, acts in enumerate(WELD):
        (ghz / f"acme_weld_cell_src_t{i}.xml").write_text(xml(*acts))
    # A copy of a weld tree under another tree ID: the same item.
    (ghz / "acme_weld_cell_copy.xml").write_text(xml(*WELD[0], tree_id="Other"))
    for i, acts in enumerate(COOK):
        (ghz / f"acme_cook_bt_t{i}.xml").write_text(xml(*acts))
    for i, acts in enumerate(PACK[:-1]):
        (ghz / f"bolt-co_pack_line_trees_t{i}.xml").write_text(xml(*acts))
    # The last packaging tree uses a sub-tree: one top-level tree, the sub-tree inlined.
    a, b = PACK[-1]
    (ghz / "bolt-co_pack_line_trees_sub.xml").write_text(
        '<root main_tree_to_execute="Main"><BehaviorTree ID="Main"><Sequence>'
        f'<{a}/><SubTree ID="Press"/></Sequence></BehaviorTree>'
        f'<BehaviorTree ID="Press"><Sequence><{b}/></Sequence></BehaviorTree></root>')
    (ghz / "solo_spin_dance.xml").write_text(xml("SpinDance", "JumpHigh"))  # a singleton
    (ghz / "broken_repo_bad.xml").write_text("<root><BehaviorTree ID='x'><Sequence>")
    nav = tmp_path / "nav2" / "humble"
    nav.mkdir(parents=True)
    (nav / "navigate_a.xml").write_text(xml("ComputePathToPose", "FollowPath"))
    (nav / "navigate_b.xml").write_text(xml("ComputePathToPose", "Spin", "BackUp"))
    (ghz / "robo_nav2_stack_navigate_w_replanning.xml").write_text(
        xml("ComputePathToPose", "FollowPath", "ClearCostmap"))
    (ghz / "robo_arm_pick_and_place.xml").write_text(xml("MoveArm", "CloseGripper"))
    (ghz / "robo_arm_grasp_cup.xml").write_text(xml("OpenGripper", "GraspCup", "LiftArm"))
    return tmp_path


# -- labels -------------------------------------------------------------------------------


def test_repo_of_rule_and_known_repos():
    name = "Adlink-ROS_BT_ros2_bt_xml_bt_nav_mememan.xml"
    assert repo_of(name) == "Adlink-ROS/BT"
    assert repo_of(name, ["Adlink-ROS/BT_ros2", "Adlink-ROS/BT", "Adlink-ROS/neuronbot2"]) \
        == "Adlink-ROS/BT_ros2"  # the longest known prefix
    assert repo_of(name, ["someone/else"]) == "Adlink-ROS/BT"  # no match: the rule
    assert repo_of("CARVE-ROBMOSYS_BTCompiler_use_cases_uc1.xml") == "CARVE-ROBMOSYS/BTCompiler"
    assert repo_of("lonely.xml") == "lonely"


def test_task_labels_from_names():
    assert task_label("x_y_nav2_bt_navigator_behavior_trees_follow_point.xml") == "navigation"
    assert task_label("dortmans_behaviortree_demo_behavior_trees_pickplace.xml") == \
        "manipulation"
    assert task_label("v_vizzy_test_arm_routines.xml") == "manipulation"
    assert task_label("a_b_alarm_clock.xml") is None  # "arm" only as a whole token
    assert task_label("t_PySC_house_navigation_pick.xml") is None  # both: left out
    assert task_label("r_s_speech.xml") is None


# -- measures by hand ---------------------------------------------------------------------


def test_retrieval_scores_by_hand():
    # Five items on a line; labels a, a, b, b, c. Cosines of 2-D vectors at angles 0, 10,
    # 20, 80, 90 degrees: the ranking of each query is by angle distance.
    angles = [0, 10, 20, 80, 90]
    v = np.array([[math.cos(math.radians(a)), math.sin(math.radians(a))] for a in angles])
    labels = [{"a"}, {"a"}, {"b"}, {"b"}, {"c"}]
    r = retrieval_scores(v, labels, k=2)
    # q0: ranking 1(a) 2 3 4 -> P@2 = 1/2, AP = 1.
    # q1: ranking 0(a)/2 tie at 10 degrees; 0 and 2 equidistant -> tie broken at random:
    #     the relevant item 0 is at rank 1 or 2 -> P@2 = 1/2 either way, AP = 1 or 1/2.
    # q2: ranking 1, 0, 3(b) -> P@2 = 0, AP = 1/3.
    # q3: ranking 4, 2(b) -> P@2 = 1/2, AP = 1/2.
    # q4 (label c) has no relevant item: not a query.
    assert r["queries"] == 4
    assert r["p_at_k"] == pytest.approx((0.5 + 0.5 + 0 + 0.5) / 4)
    assert r["map"] in (pytest.approx((1 + 1 + 1 / 3 + 1 / 2) / 4),
                        pytest.approx((1 + 0.5 + 1 / 3 + 1 / 2) / 4))
    assert r["random_p_at_k"] == pytest.approx(1 / 4)  # one relevant among 4 others


def test_separation_scores_by_hand():
    v = np.array([[1, 0], [1, 0.1], [0.9, 0], [0, 1], [0.1, 1], [1, 0.05]])
    classes = ["A", "A", "A", "B", "B", "B"]  # the last B sits among the A's
    s = separation_scores(v, classes)
    # Leave-one-out: every A and the two real B's are nearest their own centroid; the
    # misplaced B, its own class left without it, is nearest A's. Accuracy 5/6; per class
    # A 3/3 and B 2/3, so the balanced accuracy is (1 + 2/3) / 2.
    assert s["nc_accuracy"] == pytest.approx(5 / 6)
    assert s["balanced_accuracy"] == pytest.approx((1 + 2 / 3) / 2)
    assert -1 <= s["silhouette"] <= 1 and s["n_A"] == 3 and s["n_B"] == 3


# -- the pipeline on a synthetic corpus -------------------------------------------------------


def test_loading_dedups_and_labels(synthetic):
    found = load_ghzouli(synthetic / "ghzouli-btcpp")
    assert found.rejected == 1
    # 4 weld files (one a copy) + 3 cook + 6 pack + solo + 3 robo; the pack sub-tree file
    # gives one top-level tree.
    assert found.trees == 4 + 3 + 6 + 1 + 3
    assert found.duplicates == 1
    repos = sorted(sorted(it.labels)[0] for it in found.items)
    assert repos.count("acme/weld") == 3 and repos.count("acme/cook") == 3
    assert repos.count("bolt-co/pack") == 6
    sub = next(it for it in found.items if it.source.endswith("_sub.xml"))
    assert [n.id for n in sub.tree.root.leaves()] == ["BoxLid", "PressLid"]


def test_copies_in_two_repositories_are_one_item_with_both(tmp_path):
    ghz = tmp_path / "g"
    ghz.mkdir()
    (ghz / "one_fork_a.xml").write_text(xml("WeldSeam"))
    (ghz / "two_fork_a.xml").write_text(xml("WeldSeam", tree_id="Renamed"))
    found = load_ghzouli(ghz)
    assert len(found.items) == 1 and found.items[0].labels == {"one/fork", "two/fork"}


def test_precision_at_5_by_hand_with_tfidf(synthetic):
    r = evaluate_real_corpora(synthetic, methods=("tfidf",))["retrieval"]["tfidf"]
    # Vocabularies are disjoint across repositories, so TF-IDF cosines are > 0 within a
    # repository and exactly 0 across. Weld and cook queries: 2 relevant first, then
    # zeros -> 2/5; pack queries: 5 relevant -> 5/5. The solo and robo trees: no query
    # (robo has 3 trees: nav2_stack, arm, arm -> "robo/nav2" 1 tree, "robo/arm" 2 trees).
    # robo/arm queries: the two arm trees share "arm"? ("MoveArm" / "LiftArm": yes) -> 1/5.
    expected = (3 * 2 / 5 + 3 * 2 / 5 + 6 * 1 + 2 * 1 / 5) / 14
    assert r["queries"] == 14
    assert r["p_at_k"] == pytest.approx(expected)
    assert r["map"] == pytest.approx(1.0)  # every relevant item ranks above every other
    n = 16  # distinct items: 3 weld, 3 cook, 6 pack, 1 solo, 3 robo
    assert r["random_p_at_k"] == pytest.approx((6 * 2 + 6 * 5 + 2 * 1) / (n - 1) / 14)


def test_precision_at_5_with_word_equals_brute_force(synthetic):
    results = evaluate_real_corpora(synthetic, methods=("word",))
    got = results["retrieval"]["word"]["p_at_k"]
    # Brute force from the test's own list of distinct trees and repositories.
    items = (
        [("acme/weld", a) for a in WELD] + [("acme/cook", a) for a in COOK]
        + [("bolt-co/pack", a) for a in PACK] + [("solo/spin", ("SpinDance", "JumpHigh"))]
        + [("robo/nav2", ("ComputePathToPose", "FollowPath", "ClearCostmap")),
           ("robo/arm", ("MoveArm", "CloseGripper")),
           ("robo/arm", ("OpenGripper", "GraspCup", "LiftArm"))]
    )
    trees = [Tree("T", Node(Kind.SEQUENCE, "Sequence",
                            children=tuple(Node(Kind.ACTION, x) for x in acts)))
             for _, acts in items]
    vecs = WordMethod().embed(trees).vectors.astype(np.float64)
    precisions = []
    for q, (repo, _) in enumerate(items):
        if sum(1 for r2, _ in items if r2 == repo) < 2:
            continue
        scored = []
        for j in range(len(items)):
            if j != q:
                c = vecs[q] @ vecs[j] / (np.linalg.norm(vecs[q]) * np.linalg.norm(vecs[j]))
                scored.append((-c, j))
        top = [j for _, j in sorted(scored)[:5]]
        precisions.append(sum(items[j][0] == repo for j in top) / 5)
    assert got == pytest.approx(sum(precisions) / len(precisions))
    sep = results["separation"]["word"]
    assert results["separation_corpus"]["navigation"] == 3  # 2 Nav2 files + 1 named nav2
    assert results["separation_corpus"]["manipulation"] == 2
    assert 0 <= sep["nc_accuracy"] <= 1 and 0 <= sep["balanced_accuracy"] <= 1


def test_missing_corpus_is_one_clear_error(tmp_path):
    from taskkb.errors import TaskKBError

    with pytest.raises(TaskKBError, match="ghzouli-btcpp"):
        evaluate_real_corpora(tmp_path, methods=("tfidf",))


# -- the docs section ---------------------------------------------------------------------


def test_write_section_replaces_only_its_own_section(synthetic, tmp_path):
    results = evaluate_real_corpora(synthetic, methods=("tfidf",))
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n\n## Fig. 6\nkeep me\n\n" + SECTION + "\nold numbers\n\n"
                   "## Later\nkeep too\n")
    write_section(results, doc)
    text = doc.read_text()
    assert "old numbers" not in text
    assert "## Fig. 6\nkeep me" in text and text.endswith("## Later\nkeep too\n")
    assert text.count(SECTION) == 1 and "| tfidf |" in text
    assert text.index(SECTION) < text.index("## Later")
    write_section(results, doc)
    assert doc.read_text() == text  # idempotent

    other = tmp_path / "other.md"
    other.write_text("# Results\n\n## Fig. 7\nstays\n")
    write_section(results, other)
    body = other.read_text()
    assert body.startswith("# Results\n\n## Fig. 7\nstays\n\n" + SECTION)
    fresh = tmp_path / "new.md"
    write_section(results, fresh)
    assert fresh.read_text() == render_section(results)


# -- the real corpora ---------------------------------------------------------------------


def test_real_corpora_numbers_in_range_and_tfidf_beats_random():
    if not (CORPORA / "ghzouli-btcpp").is_dir():
        pytest.skip(f"real corpora absent: {CORPORA}")
    results = evaluate_real_corpora(CORPORA, methods=("word", "typed", "tfidf"))
    rc = results["retrieval_corpus"]
    assert rc["distinct_trees"] > 300 and rc["repositories"] > 100
    assert rc["distinct_trees"] + rc["duplicates"] == rc["top_level_trees"]
    for name, r in results["retrieval"].items():
        for key in ("p_at_k", "map", "random_p_at_k"):
            assert 0 <= r[key] <= 1, (name, key)
        assert r["queries"] > 300
    tfidf = results["retrieval"]["tfidf"]
    assert tfidf["p_at_k"] > 3 * tfidf["random_p_at_k"]
    sc = results["separation_corpus"]
    assert sc["navigation"] > 20 and sc["manipulation"] > 10
    for s in results["separation"].values():
        assert 0 <= s["nc_accuracy"] <= 1 and 0 <= s["balanced_accuracy"] <= 1
        assert -1 <= s["silhouette"] <= 1
