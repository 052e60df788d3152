"""`taskkb embed`: the vector of one tree, for people and for machines."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from taskkb.cli import cli
from taskkb.methods.word import WordMethod
from taskkb.tree import Kind, Node, Tree

TWO_TREES = """<root BTCPP_format="4" main_tree_to_execute="Main">
  <BehaviorTree ID="Main"><Sequence><GraspBall/><FillZzqxcup/></Sequence></BehaviorTree>
  <BehaviorTree ID="Other"><Sequence><WeldSeam/></Sequence></BehaviorTree>
</root>"""


@pytest.fixture
def tree_file(tmp_path: Path) -> Path:
    p = tmp_path / "two.xml"
    p.write_text(TWO_TREES)
    return p


def test_embed_json_shape_and_values(tree_file: Path) -> None:
    result = CliRunner().invoke(cli, ["embed", str(tree_file), "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert set(out) == {"tree", "method", "model", "dim", "norm", "vector", "oov"}
    assert out["tree"] == "Main" and out["method"] == "word"
    assert out["model"]["name"] == "glove-6b-50d" and out["dim"] == 50 == len(out["vector"])
    assert out["oov"] == ["zzqxcup"]
    expected = WordMethod().embed([Tree("Main", Node(Kind.SEQUENCE, "Sequence", children=(
        Node(Kind.ACTION, "GraspBall"), Node(Kind.ACTION, "FillZzqxcup"))))]).vectors[0]
    np.testing.assert_allclose(out["vector"], expected, atol=1e-6)
    assert out["norm"] == pytest.approx(float(np.linalg.norm(expected)), abs=1e-6)


def test_embed_picks_a_tree_and_a_method(tree_file: Path) -> None:
    result = CliRunner().invoke(
        cli, ["embed", str(tree_file), "--tree", "Other", "--method", "sentence", "--json"]
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["tree"] == "Other" and out["dim"] == 512
    assert out["norm"] == pytest.approx(1.0, abs=1e-5) and out["oov"] == []


def test_embed_human_output(tree_file: Path) -> None:
    result = CliRunner().invoke(cli, ["embed", str(tree_file)])
    assert result.exit_code == 0
    assert "glove-6b-50d" in result.output and "zzqxcup" in result.output
    assert "norm" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["embed", "MISSING.xml"], "no such file"),
        (["embed", "{bad}"], "malformed XML"),
        (["embed", "{tree}", "--tree", "Nope"], "no tree with ID 'Nope'"),
        (["embed", "{tree}", "--model", "/nonexistent/vectors.txt"], "vectors.txt"),
    ],
)
def test_user_mistakes_are_one_line_no_traceback(
    tmp_path: Path, tree_file: Path, args: list[str], message: str
) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text("<root><BehaviorTree ID='x'><A/></BehaviorTree>")
    argv = [a.format(bad=bad, tree=tree_file) for a in args]
    proc = subprocess.run([sys.executable, "-m", "taskkb.cli", *argv], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
