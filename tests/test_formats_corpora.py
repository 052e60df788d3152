"""Every file of ../shared/corpora is read, or refused with a one-line FormatError naming the
file, the line and the reason; never a crash, a traceback or another exception type."""

from __future__ import annotations

from pathlib import Path

import pytest

from taskkb.errors import FormatError
from taskkb.formats import Document, read_file
from taskkb.tree import Kind

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"

pytestmark = pytest.mark.shared


def corpus_files() -> list[Path]:
    if not CORPORA.is_dir():
        pytest.skip(f"corpora not found at {CORPORA}")
    return sorted(p for p in CORPORA.rglob("*") if p.is_file() and p.name != "README.md")


@pytest.fixture(scope="module")
def outcomes() -> dict[Path, Document | FormatError]:
    """Each corpus file read once: its Document or its FormatError (anything else fails)."""
    results: dict[Path, Document | FormatError] = {}
    crashes: list[str] = []
    for path in corpus_files():
        try:
            results[path] = read_file(path)
        except FormatError as exc:
            results[path] = exc
        except Exception as exc:  # the point of the test: nothing else may escape
            crashes.append(f"{path}: {type(exc).__name__}: {exc}")
    assert not crashes, "\n".join(crashes)
    return results


def in_folder(outcomes: dict[Path, Document | FormatError], folder: str
              ) -> dict[Path, Document | FormatError]:
    root = CORPORA / folder
    return {p: r for p, r in outcomes.items() if root in p.parents}


def test_rejections_are_one_line_and_name_file_line_reason(
    outcomes: dict[Path, Document | FormatError],
) -> None:
    rejected = {p: r for p, r in outcomes.items() if isinstance(r, FormatError)}
    assert rejected, "some corpus files are malformed: they must be refused"
    for path, err in rejected.items():
        text = str(err)
        assert "\n" not in text and "Traceback" not in text
        # resolved on both sides: ../shared may be a symbolic link
        assert err.source is not None
        assert Path(err.source).resolve().is_relative_to(CORPORA.resolve())
        assert err.source == str(path) or "included from" in err.reason
        assert err.line is not None and err.line >= 1, text
        assert text == f"{err.source}:{err.line}: {err.reason}"
        assert err.reason.strip()


def test_enough_files_yield_trees(outcomes: dict[Path, Document | FormatError]) -> None:
    ghz = in_folder(outcomes, "ghzouli-btcpp")
    assert len(ghz) == 596
    read = [d for d in ghz.values() if isinstance(d, Document)]
    assert len(read) > 400
    assert sum(len(d.trees) for d in read) > 800
    assert all(d.trees for d in read)
    for folder, count in (("nav2/humble", 12), ("nav2/jazzy", 12), ("btcpp-samples/tests", 10)):
        docs = in_folder(outcomes, folder)
        assert len(docs) == count
        assert all(isinstance(d, Document) for d in docs.values()), folder


def test_nav2_versions_and_kinds(outcomes: dict[Path, Document | FormatError]) -> None:
    for release, version in (("humble", None), ("jazzy", 4)):
        for path, doc in in_folder(outcomes, f"nav2/{release}").items():
            assert isinstance(doc, Document)
            assert doc.version == version, path
            assert doc.main_tree_id == "MainTree"
            for tree in doc.trees:
                for _, node in tree.walk():
                    if node.id in ("RecoveryNode", "RoundRobin"):
                        assert node.kind is Kind.FALLBACK
                    elif node.id == "PipelineSequence":
                        assert node.kind is Kind.SEQUENCE
                    elif node.id == "RateController":
                        assert node.kind is Kind.DECORATOR


def test_btcpp_include_chains_resolve(outcomes: dict[Path, Document | FormatError]) -> None:
    trees = CORPORA / "btcpp-samples" / "tests" / "trees"
    doc = outcomes[trees / "parent_include_child_include_parent.xml"]
    assert isinstance(doc, Document)
    assert doc.unresolved == frozenset() and doc.missing_includes == ()
    assert {Path(p).name for p in doc.includes} == {"child_include_parent.xml",
                                                    "parent_no_include.xml"}
    main = doc.main
    assert main is not None and main.id == "ParentIncludeChildIncludeParent"
    # Sequence > SubTree ChildIncludeParent > Sequence > SubTree ParentNoInclude > AlwaysSuccess
    chain = [n.id for p, n in main.walk() if p in ((), (0,), (0, 0), (0, 0, 0), (0, 0, 0, 0))]
    assert chain == ["Sequence", "ChildIncludeParent", "Sequence", "ParentNoInclude",
                     "AlwaysSuccess"]
    nested = outcomes[trees / "child" / "child_include_child.xml"]
    assert isinstance(nested, Document) and nested.unresolved == frozenset()
    example = outcomes[CORPORA / "btcpp-samples" / "examples" / "test_files" / "subtree_test.xml"]
    assert isinstance(example, Document) and example.unresolved == frozenset()
    kinds = [n.kind for n in example.trees[0].root.children]
    assert kinds == [Kind.SUBTREE, Kind.ACTION, Kind.ACTION, Kind.SUBTREE]


def test_unresolved_ids_are_really_undefined(outcomes: dict[Path, Document | FormatError]
                                             ) -> None:
    for doc in outcomes.values():
        if not isinstance(doc, Document):
            continue
        defined = {t.id for t in (*doc.trees, *doc.included_trees)}
        assert not (doc.unresolved & defined)
        leaves = {n.id for t in doc.trees for _, n in t.walk()
                  if n.kind is Kind.SUBTREE and not n.children}
        assert leaves == doc.unresolved
