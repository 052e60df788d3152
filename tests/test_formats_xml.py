"""The BehaviorTree.CPP XML reader: forms, classification, sub-trees, includes, errors.

Every expected tree is written out by hand with taskkb.tree's constructors, never produced by
the reader itself.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from taskkb.errors import FormatError
from taskkb.formats import (
    Document,
    FormatLimits,
    read_file,
    read_text,
    resolve_subtrees,
)
from taskkb.formats.btcpp import SubtreeCycleError
from taskkb.tree import Kind, Node, Tree

A, C, SEQ, FB, PAR, CTL, DEC, SUB = (
    Kind.ACTION, Kind.CONDITION, Kind.SEQUENCE, Kind.FALLBACK, Kind.PARALLEL, Kind.CONTROL,
    Kind.DECORATOR, Kind.SUBTREE,
)


def xml(body: str, root_attrs: str = "") -> str:
    return f"<root{root_attrs}>\n{body}\n</root>\n"


def one(text: str, **kw: object) -> Tree:
    doc = read_text(text, source="t.xml", fmt="xml", **kw)
    assert len(doc.trees) == 1
    return doc.trees[0]


V3_EXPLICIT = xml("""
  <BehaviorTree ID="Door">
    <Fallback name="root">
      <Sequence>
        <Condition ID="IsDoorOpen"/>
        <Action ID="PassThroughDoor" speed="0.5"/>
      </Sequence>
      <Decorator ID="RetryUntilSuccesful" num_attempts="3">
        <Action ID="OpenDoor"/>
      </Decorator>
      <Control ID="Parallel" success_threshold="1">
        <Action ID="Wait"/>
      </Control>
    </Fallback>
  </BehaviorTree>""", ' main_tree_to_execute="Door"')

V4_COMPACT = xml("""
  <BehaviorTree ID="Door">
    <Fallback name="root">
      <Sequence>
        <IsDoorOpen/>
        <PassThroughDoor speed="0.5"/>
      </Sequence>
      <RetryUntilSuccesful num_attempts="3">
        <OpenDoor/>
      </RetryUntilSuccesful>
      <Parallel success_threshold="1">
        <Wait/>
      </Parallel>
    </Fallback>
  </BehaviorTree>
  <TreeNodesModel>
    <Condition ID="IsDoorOpen"/>
    <Action ID="PassThroughDoor"><input_port name="speed"/></Action>
  </TreeNodesModel>""", ' BTCPP_format="4"')

DOOR = Tree("Door", Node(FB, "Fallback", "root", children=(
    Node(SEQ, "Sequence", children=(
        Node(C, "IsDoorOpen"),
        Node(A, "PassThroughDoor", ports={"speed": "0.5"}),
    )),
    Node(DEC, "RetryUntilSuccesful", ports={"num_attempts": "3"},
         children=(Node(A, "OpenDoor"),)),
    Node(PAR, "Parallel", ports={"success_threshold": "1"}, children=(Node(A, "Wait"),)),
)))


def test_explicit_v3_and_compact_v4_give_the_same_tree() -> None:
    v3 = read_text(V3_EXPLICIT, source="v3.xml")
    v4 = read_text(V4_COMPACT, source="v4.xml")
    assert v3.trees == (DOOR,)
    assert v4.trees == (DOOR,)
    assert v3.trees[0].content_hash == v4.trees[0].content_hash
    assert (v3.version, v4.version) == (None, 4)
    assert v3.main_tree_id == v4.main_tree_id == "Door"
    assert v3.unresolved == frozenset()


def test_btcpp_format_3_and_bad_values() -> None:
    doc = read_text(xml('<BehaviorTree ID="T"><A/></BehaviorTree>', ' BTCPP_format="3"'))
    assert doc.version == 3
    with pytest.raises(FormatError, match="BTCPP_format='5' is not supported"):
        read_text(xml('<BehaviorTree ID="T"><A/></BehaviorTree>', ' BTCPP_format="5"'))


@pytest.mark.parametrize(
    ("tag", "kind"),
    [
        ("SequenceStar", SEQ), ("SequenceWithMemory", SEQ), ("ReactiveSequence", SEQ),
        ("PipelineSequence", SEQ), ("RecoveryNode", FB), ("RoundRobin", FB),
        ("ReactiveFallback", FB), ("FallbackStar", FB), ("IfThenElse", CTL),
        ("RetryUntilSuccesful", DEC), ("RetryUntilSuccessful", DEC), ("RateController", DEC),
        ("Inverter", DEC), ("KeepRunningUntilFailure", DEC),
    ],
)
def test_known_ids_are_classified_by_the_catalog(tag: str, kind: Kind) -> None:
    t = one(xml(f'<BehaviorTree ID="T"><{tag} name="n"><Leaf/></{tag}></BehaviorTree>'))
    assert t.root == Node(kind, tag, "n", children=(Node(A, "Leaf"),))


def test_known_leaves_keep_their_kind() -> None:
    t = one(xml("""<BehaviorTree ID="T"><Sequence>
        <GoalReached/><IsBatteryLow min="0.2"/><AlwaysFailure/><ScriptCondition code="x"/>
        </Sequence></BehaviorTree>"""))
    assert [n.kind for n in t.root.children] == [C, C, A, C]


def test_unknown_tags_by_shape_and_model_wins_over_shape() -> None:
    body = """<BehaviorTree ID="T"><Sequence>
        <MyControl><A1/><A2/></MyControl>
        <MyLeaf x="1"/>
        <MyCheck/>
        <MyDeco><A3/></MyDeco>
        <MyCtl2><A4/></MyCtl2>
      </Sequence></BehaviorTree>
      <TreeNodesModel>
        <Condition ID="MyCheck"/>
        <Decorator ID="MyDeco"/>
        <Control ID="MyCtl2"/>
      </TreeNodesModel>"""
    t = one(xml(body))
    assert t.root.children == (
        Node(CTL, "MyControl", children=(Node(A, "A1"), Node(A, "A2"))),
        Node(A, "MyLeaf", ports={"x": "1"}),
        Node(C, "MyCheck"),
        Node(DEC, "MyDeco", children=(Node(A, "A3"),)),
        Node(CTL, "MyCtl2", children=(Node(A, "A4"),)),
    )


def test_model_cannot_override_a_builtin_but_can_override_nav2() -> None:
    body = """<BehaviorTree ID="T"><Sequence>
        <AlwaysSuccess/><IsBatteryLow/><PipelineSequence><X/></PipelineSequence>
      </Sequence></BehaviorTree>
      <TreeNodesModel>
        <Condition ID="AlwaysSuccess"/>
        <Action ID="IsBatteryLow"/>
        <Control ID="PipelineSequence"/>
      </TreeNodesModel>"""
    kids = one(xml(body)).root.children
    # built-in: catalog; Nav2 condition declared as action here: the file's model;
    # Nav2 sequence declared as a control node: the catalog's finer kind is kept.
    assert [n.kind for n in kids] == [A, A, SEQ]


def test_name_and_ports_exclude_id_and_name() -> None:
    t = one(xml('<BehaviorTree ID="T"><Action ID="Move" name="go" goal="{g}" ID2="x"/>'
                "</BehaviorTree>"))
    assert t.root == Node(A, "Move", "go", {"goal": "{g}", "ID2": "x"})
    assert t.root.port("goal") == "{g}"


def test_comments_are_ignored() -> None:
    t = one(xml("""<!-- a --><BehaviorTree ID="T"><!-- b --><Sequence><!-- c -->
        <A/><!-- d --></Sequence></BehaviorTree>"""))
    assert t.root == Node(SEQ, "Sequence", children=(Node(A, "A"),))


def test_double_hyphen_in_comments_is_read_as_tinyxml2_reads_it() -> None:
    """BehaviorTree.CPP (tinyxml2) ends a comment at the first ``-->`` and accepts ``--``
    inside it (XML 1.0 does not); so does taskkb, wherever the comment is."""
    body = """<!-- header -- v2 ----- -->
      <BehaviorTree ID="T"><!-- a -- b --->
        <Sequence><!----- --><A/><!-- <B/> -- not a node --></Sequence>
      </BehaviorTree>"""
    t = one(xml(body))
    assert t.root == Node(SEQ, "Sequence", children=(Node(A, "A"),))


def test_comment_rewrite_touches_comments_only() -> None:
    from taskkb.formats.safexml import relax_comments

    cdata = b'<root><A x="a--b"><![CDATA[<!-- -- -->]]></A><?pi <!-- -- --> ?>'
    assert relax_comments(cdata + b"</root>") == cdata + b"</root>"
    raw = b"<root>\n<!-- x -- y\n-- z --->\n<A/></root>"
    out = relax_comments(raw)
    # the comment ends at the first "-->": its text is " x -- y\n-- z -"
    assert out == b"<root>\n<!-- x -  y\n-  z  -->\n<A/></root>"
    assert len(out) == len(raw) and out.count(b"\n") == raw.count(b"\n")
    unclosed = b"<root><!-- a -- b"
    assert relax_comments(unclosed) is unclosed


def test_lt_in_attribute_values_is_read_as_tinyxml2_reads_it() -> None:
    """tinyxml2 reads an attribute value up to its quote, ``<`` included; so does taskkb."""
    t = one(xml("""<BehaviorTree ID="T"><Sequence>
        <SetBlackboard output_key="Back" value="<;0.5"/><Cmp op='a<b' x="1&lt;2"/>
        <!-- <A y="<"> --><![CDATA[ <x a="<"> ]]></Sequence></BehaviorTree>"""))
    assert t.root == Node(SEQ, "Sequence", children=(
        Node(A, "SetBlackboard", ports={"output_key": "Back", "value": "<;0.5"}),
        Node(A, "Cmp", ports={"op": "a<b", "x": "1<2"})))
    with pytest.raises(FormatError) as info:  # still malformed elsewhere: still refused
        read_text('<root>\n<BehaviorTree ID="T">\n<A v="<"/>\n<B></C></BehaviorTree></root>')
    assert info.value.line == 4 and "mismatch" in info.value.reason


def test_a_v3_only_decorator_used_as_a_leaf_is_the_file_s_own_action() -> None:
    """BehaviorTree.CPP v4 has no BlackboardCheckString: a leaf of that name is a node the
    file's program registers (an action, by shape); with one child it is a decorator."""
    t = one(xml("""<BehaviorTree ID="T"><Sequence>
        <BlackboardCheckString value_A="{a}" value_B="x"/>
        <BlackboardCheckString value_A="{a}" value_B="y"><Go/></BlackboardCheckString>
        <RateController/></Sequence></BehaviorTree>"""))
    kinds = [c.kind for c in t.root.children]
    assert kinds == [A, DEC, A]
    with pytest.raises(FormatError, match="control node 'Fallback' has no children"):
        one(xml('<BehaviorTree ID="T"><Fallback/></BehaviorTree>'))  # a v4 built-in


def test_errors_after_a_double_hyphen_comment_keep_their_line() -> None:
    text = ('<root>\n<!-- one -- two\n -- three -->\n<BehaviorTree ID="T">\n'
            "<Sequence>\n<A>\n</Sequence></BehaviorTree></root>")
    with pytest.raises(FormatError) as info:
        read_text(text, source="bad.xml")
    assert info.value.line == 7 and "mismatch" in info.value.reason


def test_unclosed_comment_is_still_refused() -> None:
    with pytest.raises(FormatError, match="malformed XML"):
        read_text('<root><BehaviorTree ID="T"><A/></BehaviorTree><!-- a -- b </root>')


def test_stored_source_keeps_double_hyphen_comments_for_the_lexical_index(
    tmp_path: Path,
) -> None:
    """The comment text the lexical index reads comes from the stored source, as written."""
    from taskkb.fields import task_comments
    from taskkb.kb import KnowledgeBase

    text = ('<root BTCPP_format="4"><!-- pick -- then place -->\n'
            '<BehaviorTree ID="T"><Sequence><!-- grasp -- gently --><Pick/><Place/>'
            "</Sequence></BehaviorTree></root>\n")
    path = tmp_path / "t.xml"
    path.write_text(text)
    with KnowledgeBase(str(tmp_path / "kb.sqlite")) as kb:
        report = kb.ingest([str(path)])
        assert report.stored == 1 and not report.rejected
        [task_id] = kb.store.task_ids()
        stored = kb.get(task_id)
    assert stored.source_xml == text
    assert task_comments(stored.source_xml, "T", True) == [" grasp -- gently ",
                                                            " pick -- then place "]


def test_several_trees_in_file_order_and_main() -> None:
    body = """<BehaviorTree ID="B"><X/></BehaviorTree>
      <BehaviorTree ID="A"><Y/></BehaviorTree>"""
    doc = read_text(xml(body, ' main_tree_to_execute="A"'))
    assert [t.id for t in doc.trees] == ["B", "A"]
    assert doc.main_tree_id == "A"
    assert doc.main == Tree("A", Node(A, "Y"))
    assert read_text(xml(body)).main_tree_id is None  # two trees, no attribute
    single = read_text(xml('<BehaviorTree ID="Only"><X/></BehaviorTree>'))
    assert single.main_tree_id == "Only"  # v4: the only tree is the main one


def test_main_naming_no_tree_is_a_warning_not_an_error() -> None:
    doc = read_text(xml('<BehaviorTree ID="T"><X/></BehaviorTree>',
                        ' main_tree_to_execute="Missing"'))
    assert doc.main_tree_id == "T"
    assert len(doc.warnings) == 1 and "'Missing' names no <BehaviorTree>" in doc.warnings[0]


def test_tree_without_id_gets_btcpp_s_name() -> None:
    doc = read_text(xml("<BehaviorTree><X/></BehaviorTree>"))
    assert doc.trees[0].id == "BehaviorTree_0"


def test_subtree_resolved_with_remapping_ports() -> None:
    body = """<BehaviorTree ID="Main"><Sequence>
        <SubTree ID="Grab" name="g1" target="{obj}"/>
        <SubTreePlus ID="Grab" __autoremap="true"/>
      </Sequence></BehaviorTree>
      <BehaviorTree ID="Grab"><Sequence><Open/><Close/></Sequence></BehaviorTree>"""
    doc = read_text(xml(body, ' main_tree_to_execute="Main"'))
    grab = Node(SEQ, "Sequence", children=(Node(A, "Open"), Node(A, "Close")))
    assert doc.main is not None
    assert doc.main.root.children == (
        Node(SUB, "Grab", "g1", {"target": "{obj}"}, (grab,)),
        Node(SUB, "Grab", None, {"__autoremap": "true"}, (grab,)),
    )
    assert doc.tree("Grab").root == grab
    assert doc.unresolved == frozenset()


def test_nested_subtrees_and_compact_call_by_tree_id() -> None:
    body = """<BehaviorTree ID="Main"><Sequence><Outer/><Y/></Sequence></BehaviorTree>
      <BehaviorTree ID="Outer"><SubTree ID="Inner"/></BehaviorTree>
      <BehaviorTree ID="Inner"><Z/></BehaviorTree>"""
    main = read_text(xml(body, ' main_tree_to_execute="Main"')).main
    assert main is not None
    inner = Node(SUB, "Inner", children=(Node(A, "Z"),))
    assert main.root.children[0] == Node(SUB, "Outer", children=(inner,))
    assert main.root.depth() == 4


def test_compact_tag_equal_to_its_own_tree_id_is_an_action() -> None:
    body = """<BehaviorTree ID="Scan"><Sequence><Scan x="1"/></Sequence></BehaviorTree>"""
    assert one(xml(body)).root.children == (Node(A, "Scan", ports={"x": "1"}),)


def test_subtree_cycle_is_an_error_naming_the_cycle() -> None:
    body = """<BehaviorTree ID="A"><SubTree ID="B"/></BehaviorTree>
      <BehaviorTree ID="B"><Sequence><X/><SubTree ID="C"/></Sequence></BehaviorTree>
      <BehaviorTree ID="C"><SubTree ID="A"/></BehaviorTree>"""
    with pytest.raises(SubtreeCycleError) as info:
        read_text(xml(body), source="cyc.xml")
    assert info.value.cycle == ("A", "B", "C", "A")
    assert "sub-tree cycle: A -> B -> C -> A" in str(info.value)
    assert str(info.value).startswith("cyc.xml:2:")  # the line of <BehaviorTree ID="A">


def test_unresolved_subtree_stays_a_leaf_and_is_listed() -> None:
    body = """<BehaviorTree ID="Main"><Sequence>
        <SubTree ID="Elsewhere" goal="{g}"/><X/></Sequence></BehaviorTree>"""
    doc = read_text(xml(body))
    assert doc.trees[0].root.children[0] == Node(SUB, "Elsewhere", ports={"goal": "{g}"})
    assert doc.unresolved == frozenset({"Elsewhere"})


def test_resolve_subtrees_against_a_library_is_pure() -> None:
    main = Tree("Main", Node(SEQ, "Sequence", children=(
        Node(SUB, "Lib", "call", {"p": "1"}), Node(SUB, "Gone"))))
    lib_tree = Tree("Lib", Node(SEQ, "Sequence", children=(Node(SUB, "Deeper"),)))
    deeper = Tree("Deeper", Node(C, "Ok"))
    result = resolve_subtrees([main], {"Lib": lib_tree, "Deeper": deeper})
    linked_lib = Node(SEQ, "Sequence", children=(Node(SUB, "Deeper", children=(Node(C, "Ok"),)),))
    assert result.trees[0].root.children == (
        Node(SUB, "Lib", "call", {"p": "1"}, (linked_lib,)), Node(SUB, "Gone"))
    assert result.unresolved == frozenset({"Gone"})
    assert main.root.children[0].children == ()  # the input is unchanged
    with pytest.raises(SubtreeCycleError, match="Lib -> Deeper -> Lib"):
        resolve_subtrees([main], {"Lib": lib_tree,
                                  "Deeper": Tree("Deeper", Node(SUB, "Lib"))})


def test_resolve_subtrees_mapping_input_and_default_library() -> None:
    trees = {"A": Tree("A", Node(SUB, "B")), "B": Tree("B", Node(A, "Leaf"))}
    result = resolve_subtrees(trees)
    assert result.trees[0] == Tree("A", Node(SUB, "B", children=(Node(A, "Leaf"),)))
    assert result.unresolved == frozenset()


@pytest.mark.parametrize(
    ("body", "message", "line"),
    [
        ('<BehaviorTree ID="T">\n</BehaviorTree>', "must have exactly one child node (it has 0)",
         2),
        ('<BehaviorTree ID="T">\n<A/>\n<B/></BehaviorTree>', "exactly one child node (it has 2)",
         2),
        ('<BehaviorTree ID="T">\n<Action ID="A"><B/></Action></BehaviorTree>',
         "action 'A' cannot have children", 3),
        ('<BehaviorTree ID="T">\n<Inverter/></BehaviorTree>',
         "decorator 'Inverter' must have exactly one child (it has 0)", 3),
        ('<BehaviorTree ID="T">\n<Inverter><A/><B/></Inverter></BehaviorTree>',
         "decorator 'Inverter' must have exactly one child (it has 2)", 3),
        ('<BehaviorTree ID="T">\n<Sequence/></BehaviorTree>',
         "control node 'Sequence' has no children", 3),
        ('<BehaviorTree ID="T">\n<Action name="x"/></BehaviorTree>',
         "<Action> without an ID attribute", 3),
        ('<BehaviorTree ID="T">\n<SubTree ID="S"><A/></SubTree></BehaviorTree>',
         "sub-tree reference 'S' cannot have children", 3),
        ('<BehaviorTree ID="T">\n<Sequence><BehaviorTree ID="U"><A/></BehaviorTree>'
         "</Sequence></BehaviorTree>", "<BehaviorTree> cannot appear inside a tree", 3),
        ('<BehaviorTree ID="T"><A/></BehaviorTree>\n<BehaviorTree ID="T"><B/></BehaviorTree>',
         "tree ID 'T' is defined twice (first at e.xml:2)", 3),
        ("<TreeNodesModel/>", "no <BehaviorTree> in the file", 1),
        # The element's own name is judged before its attributes.
        ('<BehaviorTree ID="T">\n<Sequence><n:Foo xmlns:n="urn:x" n:bar="1"/></Sequence>'
         "</BehaviorTree>", "namespaced element <{urn:x}Foo> is not a behavior-tree node", 3),
        ('<BehaviorTree ID="T">\n<Sequence><include xmlns:n="urn:x" n:path="a"/></Sequence>'
         "</BehaviorTree>", "<include> cannot appear inside a tree", 3),
        ('<BehaviorTree ID="T">\n<A xmlns:n="urn:x" n:bar="1"/></BehaviorTree>',
         "namespaced attribute '{urn:x}bar' on <A>", 3),
    ],
)
def test_structure_errors_name_file_line_and_reason(body: str, message: str, line: int) -> None:
    with pytest.raises(FormatError) as info:
        read_text(xml(body), source="e.xml")
    err = info.value
    assert message in err.reason
    assert (err.source, err.line) == ("e.xml", line)
    assert str(err) == f"e.xml:{line}: {err.reason}"


def test_document_element_must_be_root() -> None:
    with pytest.raises(FormatError, match=r"document element is <tree>, not <root>"):
        read_text("<tree/>", source="x.xml")


# ----------------------------------------------------------------------------------------
# <include>


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def test_includes_relative_to_the_including_file(tmp_path: Path) -> None:
    write(tmp_path / "sub" / "deep" / "leaf.xml",
          xml('<BehaviorTree ID="Leaf"><Sequence><Z/></Sequence></BehaviorTree>'))
    write(tmp_path / "sub" / "mid.xml", xml(
        '<include path="deep/leaf.xml"/>\n'
        '<BehaviorTree ID="Mid"><Fallback><SubTree ID="Leaf"/><Y/></Fallback></BehaviorTree>'
        '<TreeNodesModel><Condition ID="Y"/></TreeNodesModel>'))
    top = write(tmp_path / "top.xml", xml(
        '<include path="sub/mid.xml"/>\n'
        '<BehaviorTree ID="Top"><Sequence><SubTree ID="Mid"/><Y/></Sequence></BehaviorTree>'))
    doc = read_file(top)
    leaf = Node(SEQ, "Sequence", children=(Node(A, "Z"),))
    mid = Node(FB, "Fallback", children=(Node(SUB, "Leaf", children=(leaf,)), Node(C, "Y")))
    assert doc.trees == (Tree("Top", Node(SEQ, "Sequence", children=(
        Node(SUB, "Mid", children=(mid,)), Node(C, "Y")))),)  # the included model counts
    assert [Path(p).name for p in doc.includes] == ["leaf.xml", "mid.xml"]
    assert {t.id for t in doc.included_trees} == {"Leaf", "Mid"}
    assert doc.unresolved == frozenset()


def test_include_diamond_is_read_once(tmp_path: Path) -> None:
    write(tmp_path / "common.xml", xml('<BehaviorTree ID="Common"><Z/></BehaviorTree>'))
    write(tmp_path / "a.xml", xml('<include path="common.xml"/>'
                                  '<BehaviorTree ID="A"><SubTree ID="Common"/></BehaviorTree>'))
    write(tmp_path / "b.xml", xml('<include path="./common.xml"/>'
                                  '<BehaviorTree ID="B"><SubTree ID="Common"/></BehaviorTree>'))
    top = write(tmp_path / "top.xml", xml(
        '<include path="a.xml"/><include path="b.xml"/>'
        '<BehaviorTree ID="Top"><Sequence><SubTree ID="A"/><SubTree ID="B"/></Sequence>'
        "</BehaviorTree>"))
    doc = read_file(top)
    assert len(doc.includes) == 3
    assert doc.trees[0].root.size() == 7


def test_include_cycle_is_an_error_naming_the_files(tmp_path: Path) -> None:
    for me, other in (("A", "b"), ("B", "a")):
        write(tmp_path / f"{me.lower()}.xml",
              xml(f'<include path="{other}.xml"/><BehaviorTree ID="{me}"><X/></BehaviorTree>'))
    with pytest.raises(FormatError) as info:
        read_file(tmp_path / "a.xml")
    message = str(info.value)
    assert "include cycle:" in message
    assert message.count("a.xml") >= 2 and "b.xml" in message
    assert "\n" not in message


def test_missing_include_is_recorded_and_its_trees_stay_unresolved(tmp_path: Path) -> None:
    top = write(tmp_path / "top.xml", xml(
        '<include path="gone.xml"/><include ros_pkg="nav" path="x.xml"/>'
        '<BehaviorTree ID="T"><SubTree ID="FromGone"/></BehaviorTree>'))
    doc = read_file(top)
    assert doc.unresolved == frozenset({"FromGone"})
    assert len(doc.missing_includes) == 2
    assert "gone.xml (no such file)" in doc.missing_includes[0]
    assert "ROS package 'nav'" in doc.missing_includes[1]


def test_text_without_base_dir_does_not_follow_includes(tmp_path: Path) -> None:
    write(tmp_path / "inc.xml", xml('<BehaviorTree ID="I"><X/></BehaviorTree>'))
    text = xml('<include path="inc.xml"/><BehaviorTree ID="T"><SubTree ID="I"/></BehaviorTree>')
    assert read_text(text).unresolved == frozenset({"I"})
    assert read_text(text, base_dir=tmp_path).unresolved == frozenset()


def test_include_of_a_broken_file_names_that_file(tmp_path: Path) -> None:
    write(tmp_path / "bad.xml", "<root>\n<BehaviorTree ID='B'>\n<A>\n</root>")
    top = write(tmp_path / "top.xml", xml('<include path="bad.xml"/>'
                                          '<BehaviorTree ID="T"><X/></BehaviorTree>'))
    with pytest.raises(FormatError) as info:
        read_file(top)
    assert info.value.source is not None and info.value.source.endswith("bad.xml")
    assert info.value.line == 4
    assert "included from" in info.value.reason and "top.xml:2" in info.value.reason


def test_include_count_is_bounded(tmp_path: Path) -> None:
    for i in range(6):
        nxt = f'<include path="f{i + 1}.xml"/>' if i < 5 else ""
        write(tmp_path / f"f{i}.xml", xml(f'{nxt}<BehaviorTree ID="T{i}"><X/></BehaviorTree>'))
    assert len(read_file(tmp_path / "f0.xml").includes) == 5
    with pytest.raises(FormatError, match="more than 3 included files"):
        read_file(tmp_path / "f0.xml", FormatLimits(max_includes=3))


def test_read_file_dispatches_on_extension_and_sniffs(tmp_path: Path) -> None:
    text = xml('<BehaviorTree ID="T"><X/></BehaviorTree>')
    for name in ("t.xml", "t.bt", "noext"):
        doc = read_file(write(tmp_path / name, text))
        assert isinstance(doc, Document) and doc.format == "btcpp-xml"
        assert doc.source == str(tmp_path / name)
    with pytest.raises(FormatError, match="malformed JSON"):
        read_file(write(tmp_path / "x.json", text))  # .json is read as JSON
    with pytest.raises(FormatError, match="neither XML nor JSON"):
        read_file(write(tmp_path / "x.txt", "hello"))
