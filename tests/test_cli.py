"""Every `taskkb` command through click's CliRunner, its JSON shapes and its user errors."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from taskkb.cli import cli
from taskkb.formats import read_file
from taskkb.methods.word import WordMethod
from taskkb.similarity import angular_similarity, magnitude_matrix
from taskkb.tree import Kind, Node, Tree

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "corpus"
TRANSFER = CORPUS / "extra" / "transfer"


def run(db: Path, *args: str, ok: bool = True):
    result = CliRunner().invoke(cli, ["--db", str(db), *args], catch_exceptions=False)
    if ok:
        assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "kb.sqlite"
    run(path, "ingest", str(CORPUS / "train"), str(CORPUS / "extra"))
    return path


def all_commands() -> list[str]:
    names = []
    for name, cmd in cli.commands.items():
        if hasattr(cmd, "commands"):
            names.extend(f"{name} {sub}" for sub in cmd.commands)
        else:
            names.append(name)
    return names


def test_every_command_is_documented() -> None:
    doc = (ROOT / "docs" / "cli.md").read_text()
    headings = set(re.findall(r"^## taskkb (.+)$", doc, flags=re.M))
    missing = [c for c in all_commands() if c not in headings]
    assert not missing, f"commands missing from docs/cli.md: {missing}"
    for c in ["init", "ingest", "embed", "similar", "transfer", "compare", "show", "list",
              "remove", "index rebuild", "index check", "db upgrade", "plot pca"]:
        assert c in all_commands()


@pytest.mark.parametrize("command", all_commands())
def test_every_command_has_help_with_an_example(command: str) -> None:
    result = CliRunner().invoke(cli, [*command.split(), "--help"])
    assert result.exit_code == 0
    assert "Example" in result.output or command in ("db", "index", "plot")


def test_top_level_help_and_version() -> None:
    result = CliRunner().invoke(cli, ["-h"])
    assert result.exit_code == 0 and "Example" in result.output
    version = CliRunner().invoke(cli, ["--version"])
    assert version.exit_code == 0 and re.search(r"\d+\.\d+\.\d+", version.output)


def test_init_and_db_upgrade(tmp_path: Path) -> None:
    path = tmp_path / "new.sqlite"
    assert "0 tasks" in run(path, "init").output
    assert "already at" in run(path, "db", "upgrade").output


def test_list_show_and_json(db: Path) -> None:
    listed = json.loads(run(db, "list", "--category", "welding", "--json").output)
    assert {t["category"] for t in listed} == {"welding"}
    assert sum(t["tags"] == ["train"] for t in listed) == 10  # the extras are welding too
    first = listed[0]
    shown = json.loads(run(db, "show", str(first["id"]), "--json").output)
    assert shown["tree"] == first["tree"] and shown["nodes"] > 1
    xml = run(db, "show", str(first["id"]), "--xml").output
    assert xml.startswith("<?xml") and f'ID="{first["tree"]}"' in xml
    text = run(db, "show", str(first["id"])).output
    assert "Sequence" in text and first["tree"] in text


def test_similar_json_shape_and_exclusion(db: Path) -> None:
    out = json.loads(run(db, "similar", "--id", "2", "-k", "4", "--json").output)
    assert [r["rank"] for r in out] == [1, 2, 3, 4]
    assert all({"rank", "id", "tree", "category", "score"} <= set(r) for r in out)
    assert 2 not in [r["id"] for r in out]
    scores = [r["score"] for r in out]
    assert scores == sorted(scores, reverse=True)
    by_file = json.loads(run(db, "similar", str(CORPUS / "train" / "cooking" /
                                               "c02_cucumber_and_water.xml"),
                             "-k", "3", "--json").output)
    assert "c02_cucumber_and_water" not in [r["tree"] for r in by_file]
    by_text = json.loads(run(db, "similar", "--text", "weld the steel seam", "-k", "3",
                             "--category", "welding", "--json").output)
    assert {r["category"] for r in by_text} == {"welding"}
    magnitude = json.loads(run(db, "similar", "--id", "2", "-k", "3", "--measure",
                               "magnitude", "--json").output)
    mags = [r["score"] for r in magnitude]
    assert mags == sorted(mags, reverse=True) and all(0 <= m <= 1 for m in mags)


def test_compare_matrices_and_plot(db: Path, tmp_path: Path) -> None:
    files = sorted((CORPUS / "extra" / "fig8").glob("*.xml"))[:3]
    png = tmp_path / "m.png"
    out = json.loads(run(db, "compare", *map(str, files), "id:2", "--plot", str(png),
                         "--json").output)
    ang, mag = np.array(out["angular"]), np.array(out["magnitude"])
    assert ang.shape == mag.shape == (4, 4)
    np.testing.assert_allclose(np.diag(ang), 1, atol=1e-6)
    vecs = WordMethod().embed([read_file(f).trees[0] for f in files]).vectors
    np.testing.assert_allclose(mag[:3, :3], magnitude_matrix(vecs), atol=1e-6)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_pca(db: Path, tmp_path: Path) -> None:
    png = tmp_path / "pca.png"
    result = run(db, "plot", "pca", str(png))
    assert "tasks drawn" in result.output
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 300 and height > 300


def test_index_check_and_rebuild(db: Path) -> None:
    check = json.loads(run(db, "index", "check", "--json").output)
    assert check["status"] == "ok" and check["vectors_in_index"] == check["vectors_in_db"]
    assert "rebuilt" in run(db, "index", "rebuild").output
    Path(check["path"]).write_bytes(b"junk")
    broken = run(db, "index", "check", ok=False)
    assert broken.exit_code == 1 and "unreadable" in broken.output
    run(db, "similar", "--id", "1", "-k", "1")  # the next query repairs it
    assert json.loads(run(db, "index", "check", "--json").output)["status"] == "ok"


def test_remove(tmp_path: Path) -> None:
    path = tmp_path / "r.sqlite"
    run(path, "ingest", str(CORPUS / "train" / "welding"))
    assert "removed 2 tasks" in run(path, "remove", "1", "2").output
    assert len(json.loads(run(path, "list", "--json").output)) == 8
    bad = run(path, "remove", "3", "999", ok=False)
    assert bad.exit_code == 1 and "999" in bad.output
    assert len(json.loads(run(path, "list", "--json").output)) == 8  # nothing deleted


def test_transfer_exact_with_derived_k_and_paper_factor_lower(tmp_path: Path) -> None:
    """The issue's transfer test: build a source, replace a sub-tree symbolically, compare."""
    act = lambda name: Node(Kind.ACTION, name)  # noqa: E731
    seq = lambda *c: Node(Kind.SEQUENCE, "Sequence", children=c)  # noqa: E731
    source = Tree("Serve", seq(act("GraspDish"),
                               seq(seq(act("PickKnife"), act("SliceSalmon")), act("CoverDish")),
                               act("PushDish")))
    new_sub = seq(act("PickLadle"), act("StirSoup"), act("PourSoup"))
    replaced = source.replace("1/0", new_sub)
    from taskkb.formats import write_xml

    src_file, sub_file = tmp_path / "src.xml", tmp_path / "sub.xml"
    src_file.write_text(write_xml(source))
    sub_file.write_text(write_xml(Tree("Soup", new_sub)))
    others = tmp_path / "others"
    others.mkdir()
    (others / "replaced.xml").write_text(write_xml(Tree("Replaced", replaced.root)))
    db = tmp_path / "t.sqlite"
    run(db, "ingest", str(CORPUS / "train"), str(others), str(src_file))

    exact = json.loads(run(db, "transfer", str(src_file), "--replace", "1/0", "--with",
                           str(sub_file), "-k", "3", "--json").output)
    assert set(exact) >= {"answers", "factor", "sim_to_source", "sim_to_replaced",
                          "cosine_to_replaced"}
    # The derived k: 1 / (p(1)/3 * p(0)/2) with p(i) = exp(-i/5), computed here by hand.
    assert exact["factor"] == pytest.approx(6 * np.exp(0.2))
    assert exact["cosine_to_replaced"] == pytest.approx(1.0, abs=1e-6)
    assert exact["answers"][0]["tree"] == "Replaced"
    assert "Serve" not in [a["tree"] for a in exact["answers"]]  # the source is excluded
    # Independently: h from the three embeddings equals the replaced tree's vector.
    m = WordMethod()
    h_src, h_old, h_new, h_rep = m.embed([source, Tree("o", source.node_at("1/0")),
                                          Tree("n", new_sub), replaced]).vectors
    k = 6 * np.exp(0.2)
    np.testing.assert_allclose(h_src - h_old / k + h_new / k, h_rep, atol=1e-6)

    paper = json.loads(run(db, "transfer", str(src_file), "--replace", "1/0", "--with",
                           str(sub_file), "--factor", "6", "--json").output)
    assert paper["factor"] == 6
    assert paper["cosine_to_replaced"] < exact["cosine_to_replaced"] - 1e-6
    assert paper["sim_to_replaced"] == pytest.approx(
        angular_similarity(h_src - h_old / 6 + h_new / 6, h_rep), abs=1e-6)

    out = tmp_path / "applied.xml"
    human = run(db, "transfer", str(src_file), "--replace", "1/0", "--with", str(sub_file),
                "--apply", str(out)).output
    assert "Sim(h, replaced)" in human
    assert read_file(out).trees[0].root == replaced.root


def test_transfer_by_subtree_id_and_stored_ids(db: Path) -> None:
    listed = {t["tree"]: t["id"] for t in json.loads(run(db, "list", "--json").output)}
    src, sub = listed["transfer_source"], listed["transfer_target_sub"]
    out = json.loads(run(db, "transfer", f"id:{src}", "--replace", "1/0", "--with",
                         f"id:{sub}", "-k", "2", "--json").output)
    assert out["answers"][0]["tree"] == "transfer_target"
    assert src not in [a["id"] for a in out["answers"]]
    sentence = run(db, "transfer", f"id:{src}", "--replace", "1/0", "--with", f"id:{sub}",
                   "--method", "sentence", ok=False)
    assert sentence.exit_code == 1 and "sentence" in sentence.output


def test_transfer_where_can_be_a_subtree_id(tmp_path: Path) -> None:
    xml = ('<root BTCPP_format="4" main_tree_to_execute="Main"><BehaviorTree ID="Main">'
           '<Sequence><PickCup/><SubTree ID="Pour"/></Sequence></BehaviorTree>'
           '<BehaviorTree ID="Pour"><Sequence><GraspBottle/><PourWater/></Sequence>'
           "</BehaviorTree></root>")
    src = tmp_path / "main.xml"
    src.write_text(xml)
    new = tmp_path / "new.xml"
    new.write_text('<root BTCPP_format="4"><BehaviorTree ID="Stir"><Sequence><StirSoup/>'
                   "</Sequence></BehaviorTree></root>")
    db = tmp_path / "s.sqlite"
    run(db, "ingest", str(CORPUS / "train" / "cooking"))
    out = json.loads(run(db, "transfer", str(src), "--replace", "Pour", "--with", str(new),
                         "--json").output)
    assert out["path"] == "1" and out["cosine_to_replaced"] == pytest.approx(1, abs=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["similar", "MISSING.xml"], "no such file"),
        (["similar", "--id", "999"], "no task with id 999"),
        (["show", "999"], "no task with id 999"),
        (["similar", "{bad}"], "malformed XML"),
        (["transfer", "{good}", "--replace", "7/7", "--with", "{good}"], "no child 7"),
        (["transfer", "{good}", "--replace", "Nope", "--with", "{good}"], "neither a path"),
        (["compare", "{good}", "id:abc"], "id:N"),
        (["ingest", "nothing/here"], "no such file or directory"),
    ],
)
def test_user_errors_are_one_line(db: Path, tmp_path: Path, args: list[str],
                                  message: str) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text("<root><BehaviorTree ID='x'><A/></BehaviorTree>")
    good = CORPUS / "train" / "cooking" / "c01_slice_salmon.xml"
    argv = [a.format(bad=bad, good=good) for a in args]
    result = CliRunner().invoke(cli, ["--db", str(db), *argv])
    assert result.exit_code == 1, result.output
    assert message in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("args", [["similar", "--id", str(2**64)], ["show", str(2**63)],
                                  ["remove", "3", str(2**63)]])
def test_an_id_beyond_sqlites_integers_is_a_usage_error(db: Path, args: list[str]) -> None:
    result = CliRunner().invoke(cli, ["--db", str(db), *args])
    assert result.exit_code == 2, result.output
    assert "is not in the range" in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_empty_knowledge_base_is_a_clear_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["--db", str(tmp_path / "e.sqlite"), "similar",
                                      "--text", "pick cup"])
    assert result.exit_code == 1 and "no tasks yet" in result.output
