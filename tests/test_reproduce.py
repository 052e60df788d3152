"""`taskkb reproduce`: the paper's Section IV on the bundled corpus, in the reduced setting.

The run's numbers are checked for range and, where it is cheap, recomputed here from the raw
vectors with numpy (Fig. 10, Fig. 7, Table III's counts, the knowledge-base rank).
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from taskkb.errors import TaskKBError
from taskkb.experiments import paper, report

CORPUS = Path(__file__).resolve().parents[1] / "corpus"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURE_KEYS = {"fig6", "fig7", "fig8", "fig9", "table3", "fig10"}
TOP_KEYS = {"fig6", "fig7", "fig8", "table3", "fig10", "models", "paper", "settings", "run",
            "figures"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Two reduced runs into fresh directories; the first also writes a docs page."""
    base = tmp_path_factory.mktemp("reproduce")
    docs = base / "docs" / "results.md"
    first = paper.run_reproduction(base / "a", quick=True, seed=0, docs_path=docs)
    second = paper.run_reproduction(base / "b", quick=True, seed=0)
    return {"base": base, "a": first, "b": second, "docs": docs}


def _angular(u: np.ndarray, v: np.ndarray) -> float:
    cos = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return 1 - 2 * math.acos(max(-1.0, min(1.0, cos))) / math.pi


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _walk(value: Any, key: str = "") -> list[tuple[str, Any]]:
    """Every (key, leaf) of a nested dict/list."""
    if isinstance(value, dict):
        return [kv for k, v in value.items() for kv in _walk(v, str(k))]
    if isinstance(value, list):
        return [kv for v in value for kv in _walk(v, key)]
    return [(key, value)]


def _corpus_vectors() -> tuple[list[dict[str, Any]], list, np.ndarray]:
    """Manifest entries, trees and word-method vectors, computed here."""
    from taskkb.formats import read_file
    from taskkb.methods import get_method

    entries = json.loads((CORPUS / "manifest.json").read_text())["files"]
    trees = [read_file(CORPUS / e["path"]).tree(e["tree_id"]) for e in entries]
    vectors = get_method("word").embed(trees).vectors.astype(np.float64)
    return entries, trees, vectors


def test_outputs_exist(runs: dict[str, Any]) -> None:
    out = runs["base"] / "a"
    assert (out / "results.md").stat().st_size > 1000
    data = json.loads((out / "results.json").read_text())
    assert set(data) >= TOP_KEYS
    assert data == runs["a"]  # the returned dict is what results.json holds
    assert set(data["figures"]) == FIGURE_KEYS
    for rel in data["figures"].values():
        png = out / rel
        assert png.stat().st_size > 2000
        width, height = _png_size(png)
        assert width > 100 and height > 100
    for name in ("word", "sentence"):
        assert set(data["fig6"][name]) >= {"kmeans_purity", "kmeans_ari",
                                           "loo_centroid_accuracy"}
        assert set(data["table3"][name]["raw"]) >= {"val_accuracy", "test_accuracy",
                                                   "confusion_test"}
        assert set(data["fig10"][name]) >= {"sim_source", "sim_paper_k", "sim_exact_k",
                                            "rank_exact_k"}


def test_docs_page_links_figures_and_keeps_real_trees_heading(runs: dict[str, Any]) -> None:
    docs: Path = runs["docs"]
    text = docs.read_text()
    links = [line.split("](", 1)[1].rstrip(")") for line in text.splitlines()
             if line.startswith("![")]
    assert len(links) == len(FIGURE_KEYS)
    for link in links:
        assert link.startswith("figures/")
        assert (docs.parent / link).read_bytes()[:8] == PNG_MAGIC
    assert report.REAL_TREES_HEADING + "\n" in text
    assert report.REAL_TREES_PLACEHOLDER in text
    assert "0.961" in text and "0.975" in text and "0.887" in text
    # The real-trees section another module filled survives a rewrite; the rest is replaced.
    filled = text.replace(report.REAL_TREES_PLACEHOLDER, "precision@5 is 0.42 here")
    filled += "\n## Later section\n\nkept too\n"
    again = report.render(runs["a"], previous=filled)
    assert "precision@5 is 0.42 here" in again
    assert "kept too" not in again
    assert again.count(report.REAL_TREES_HEADING) == 1


def test_numbers_in_range(runs: dict[str, Any]) -> None:
    r = runs["a"]
    accuracies = [v for k, v in _walk(r) if "accuracy" in k and isinstance(v, float)]
    assert len(accuracies) > 20
    assert all(0.0 <= v <= 1.0 for v in accuracies)
    for name in ("word", "sentence"):
        f6 = r["fig6"][name]
        assert 0 <= f6["kmeans_purity"] <= 1 and -1 <= f6["kmeans_ari"] <= 1
        for scope in ("shown", "all30"):
            s = r["fig7"][name][scope]
            assert 0 <= s["intra_above"] <= 1 and 0 <= s["inter_below"] <= 1
        mag = np.asarray(r["fig8"][name]["magnitude"])
        assert mag.min() >= 0 and mag.max() <= 1 + 1e-12
        ang = np.asarray(r["fig8"][name]["angular"])
        assert ang.min() >= -1 and ang.max() <= 1 + 1e-12
        f10 = r["fig10"][name]
        for key in ("rank_source", "rank_paper_k", "rank_exact_k"):
            assert 1 <= f10[key] <= f10["candidates"]
        conf = np.asarray(r["table3"][name]["raw"]["confusion_test"])
        assert conf.shape == (4, 4) and conf.sum() == r["table3"]["split"]["test"]
        assert conf.trace() / conf.sum() == pytest.approx(
            r["table3"][name]["raw"]["test_accuracy"])
    # The word method's arithmetic is exact with k = 1/path_weight.
    assert abs(r["fig10"]["word"]["cosine_exact_k"] - 1) < 1e-6
    # The sentence encoder's vectors have unit length: Eq. (5) is 1 everywhere.
    assert r["fig8"]["sentence"]["magnitudes_all_one"]
    assert np.allclose(r["fig8"]["sentence"]["magnitude"], 1.0, atol=1e-5)


def test_fig8_same_actions(runs: dict[str, Any]) -> None:
    """Same actions in other structures: the word method's Eq. (4) stays above the typical
    inter-category value, repeated trees are exactly parallel, and Eq. (5) tells them apart."""
    f8 = runs["a"]["fig8"]
    word = f8["word"]
    assert word["angular_min"] > runs["a"]["fig7"]["word"]["all30"]["inter_mean"]
    by_pair = {(p["a"], p["b"]): p for p in word["pairs"]}
    repeat = by_pair[("fig8_flat", "fig8_repeat2")]
    assert repeat["cosine"] == pytest.approx(1.0, abs=1e-6)
    assert repeat["magnitude"] < 0.99
    names = f8["trees"]
    assert len(word["angular"]) == len(names) == len(word["norms"])


def test_fig10_recomputed_with_numpy(runs: dict[str, Any]) -> None:
    r = runs["a"]["fig10"]
    entries, trees, vec = _corpus_vectors()
    idx = {e["tree_id"]: i for i, e in enumerate(entries)}
    src, tgt, src_sub, tgt_sub = (vec[idx[r["trees"][k]]]
                                  for k in ("source", "target", "source_sub", "target_sub"))
    # The exact factor from the source's shape: each step down multiplies by e^(-i/5)/m.
    node, weight = trees[idx[r["trees"]["source"]]].root, 1.0
    for i in map(int, r["path"].split("/")):
        weight *= math.exp(-i / 5) / len(node.children)
        node = node.children[i]
    assert r["k_exact"] == pytest.approx(1 / weight, rel=1e-12)
    k = r["k_paper"]
    assert r["word"]["sim_source"] == pytest.approx(_angular(tgt, src), abs=1e-9)
    assert r["word"]["sim_paper_k"] == pytest.approx(
        _angular(tgt, src - src_sub / k + tgt_sub / k), abs=1e-9)
    exact = src - weight * src_sub + weight * tgt_sub
    assert np.linalg.norm(exact - tgt) / np.linalg.norm(tgt) < 1e-5
    # The knowledge base's rank of the target: brute force over every other stored tree.
    others = [i for i in range(len(entries)) if i != idx[r["trees"]["source"]]]
    scores = {entries[i]["tree_id"]: _angular(exact, vec[i]) for i in others}
    ranked = sorted(scores, key=scores.get, reverse=True)
    assert r["word"]["candidates"] == len(others)
    assert r["word"]["rank_exact_k"] == ranked.index(r["trees"]["target"]) + 1


def test_fig7_and_table3_recomputed(runs: dict[str, Any]) -> None:
    res = runs["a"]
    f7 = res["fig7"]
    assert len(f7["trees"]) == 12
    assert [f7["categories"].count(c) for c in paper.CATEGORIES] == [4, 4, 4]
    for name in ("word", "sentence"):
        m = np.asarray(f7[name]["matrix"])
        intra = [m[i, j] for i, j in itertools.combinations(range(12), 2)
                 if f7["categories"][i] == f7["categories"][j]]
        inter = [m[i, j] for i, j in itertools.combinations(range(12), 2)
                 if f7["categories"][i] != f7["categories"][j]]
        shown = f7[name]["shown"]
        assert (len(intra), len(inter)) == (shown["n_intra"], shown["n_inter"]) == (18, 48)
        assert shown["intra_above"] == pytest.approx(np.mean(np.asarray(intra) > 0.6))
        assert shown["inter_below"] == pytest.approx(np.mean(np.asarray(inter) < 0.4))
    entries = json.loads((CORPUS / "manifest.json").read_text())["files"]
    for split in ("train", "test"):
        cats = [e["category"] for e in entries if e["split"] == split]
        counts = {"C-W": 0, "W-P": 0, "C-P": 0, "same": 0}
        for a, b in itertools.combinations(cats, 2):
            key = ("same" if a == b else
                   {frozenset({"cooking", "welding"}): "C-W",
                    frozenset({"welding", "packaging"}): "W-P",
                    frozenset({"cooking", "packaging"}): "C-P"}[frozenset({a, b})])
            counts[key] += 1
        assert res["table3"][f"counts_{split}"] == counts
    assert res["table3"]["counts_train"] == res["paper"]["table3_counts"]
    assert res["table3"]["word"]["input_dim"] == 2 * res["models"]["word"]["dim"]


def test_deterministic(runs: dict[str, Any]) -> None:
    a = {k: v for k, v in runs["a"].items() if k != "run"}
    b = {k: v for k, v in runs["b"].items() if k != "run"}
    assert a == b


def test_seed_changes_the_split(tmp_path: Path, runs: dict[str, Any]) -> None:
    """A different seed is really used (the relatedness split and MLP differ)."""
    from taskkb.experiments.paper import Settings, embed_corpus, load_corpus, table3_relatedness

    corpus = load_corpus(CORPUS)
    vectors = embed_corpus(corpus, ("word",))["word"].vectors
    other = table3_relatedness(vectors, corpus, Settings.make(True, 7))
    same = runs["a"]["table3"]["word"]["raw"]
    assert other["raw"]["sweep_seeds"] == [7, 8]
    assert (other["raw"]["sweep_test_accuracy"], other["raw"]["confusion_test"]) != (
        same["sweep_test_accuracy"], same["confusion_test"])


def test_missing_corpus_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(TaskKBError, match="manifest"):
        paper.run_reproduction(tmp_path / "out", quick=True, corpus_dir=tmp_path / "nothing")
    proc = subprocess.run(
        [sys.executable, "-m", "taskkb.experiments.paper", "--out", str(tmp_path / "o"),
         "--quick", "--corpus", str(tmp_path / "nothing")],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_module_entry_point(tmp_path: Path) -> None:
    """``python -m taskkb.experiments.paper --out DIR --quick`` writes every output."""
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "taskkb.experiments.paper", "--out", str(out), "--quick"],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Table III test accuracy" in proc.stdout
    data = json.loads((out / "results.json").read_text())
    assert set(data) >= TOP_KEYS
    for rel in data["figures"].values():
        assert (out / rel).read_bytes()[:8] == PNG_MAGIC
