"""The reproduction's corpus and settings: the paper's constants and numbers, the run's knobs
(:class:`Settings`), the bundled corpus (:func:`load_corpus`) and its vectors
(:func:`embed_corpus`). Used by :mod:`taskkb.experiments.paper_measures` and
:mod:`taskkb.experiments.paper`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError

if TYPE_CHECKING:
    import numpy as np

    from taskkb.methods import EmbeddingMethod
    from taskkb.tree import Tree

METHODS = ("word", "sentence")
CATEGORIES = ("welding", "cooking", "packaging")
SHORT = {"welding": "W", "cooking": "C", "packaging": "P"}
# Table III: the similarity score of a pair of categories (same category: 4).
PAIR_SCORES = {
    frozenset(("cooking", "welding")): 1,
    frozenset(("welding", "packaging")): 2,
    frozenset(("cooking", "packaging")): 3,
}
SAME_CATEGORY_SCORE = 4
SCORE_NAMES = {1: "C-W", 2: "W-P", 3: "C-P", 4: "same"}
# Fig. 7: the structures of the 4 trees shown per category (spread over sizes 3-9 actions).
FIG7_STRUCTURES = (1, 4, 7, 10)
INTRA_THRESHOLD = 0.6
INTER_THRESHOLD = 0.4
VALIDATION_PAIRS = 87

# The paper's numbers and claims, typed in from its text (Section IV).
PAPER = {
    "models": {
        "word": "GloVe twitter 200d (gensim glove-twitter-200)",
        "sentence": "Universal Sentence Encoder, transformer version (512-d)",
    },
    "fig6": "30 trees in 3 clusters; every tree in the correct cluster (both methods)",
    "fig7_intra": "intra-category similarity mostly over 0.6",
    "fig7_inter": "the majority of inter-category similarities below 0.4",
    "fig7_sentence": "the sentence method is better at telling cooking from packaging",
    "fig8_eq4_min": 0.99,
    "fig8": "Eq. (5): trees of similar size have high magnitude similarity (word method)",
    "table3_counts": {"C-W": 100, "W-P": 100, "C-P": 100, "same": 135},
    "table3_split": {"train": 348, "validation": 87, "test": 435},
    "table3_test_accuracy": 0.961,
    "fig10_sim_estimate": 0.975,
    "fig10_sim_source": 0.887,
    "fig10_k": 6,
}


@dataclass(frozen=True)
class Settings:
    """Knobs of a run; ``quick`` is the reduced setting the tests use."""

    quick: bool = False
    seed: int = 0
    mlp_hidden: tuple[int, int] = (100, 25)
    mlp_learning_rate: float = 0.1
    mlp_max_iter: int = 1000
    sweep_seeds: int = 10
    lr_grid: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3)
    kmeans_init: int = 10
    dpi: int = 150

    @classmethod
    def make(cls, quick: bool, seed: int) -> Settings:
        """The full or the reduced setting."""
        if quick:
            return cls(quick=True, seed=seed, mlp_max_iter=60, sweep_seeds=2, lr_grid=(0.1, 0.3),
                       kmeans_init=4, dpi=50)
        return cls(quick=False, seed=seed)


# -- the corpus ---------------------------------------------------------------------------


@dataclass
class Corpus:
    """The bundled corpus: its manifest entries and their (main) trees, in manifest order."""

    root: Path
    entries: list[dict[str, Any]]
    trees: list[Tree]
    transfer: dict[str, Any]

    def where(self, **conds: Any) -> list[int]:
        """Indices of the entries whose fields equal ``conds``."""
        return [i for i, e in enumerate(self.entries)
                if all(e.get(k) == v for k, v in conds.items())]

    def index_of(self, tree_id: str) -> int:
        """Index of the entry of a tree ID."""
        for i, e in enumerate(self.entries):
            if e["tree_id"] == tree_id:
                return i
        raise TaskKBError(f"{self.root / 'manifest.json'}: no tree {tree_id!r}")

    def files(self) -> list[Path]:
        """Every listed file's path."""
        return [self.root / e["path"] for e in self.entries]


def default_corpus_dir() -> Path:
    """The bundled corpus: beside the package in a checkout, else ``./corpus``."""
    for candidate in (Path(__file__).resolve().parents[2] / "corpus", Path.cwd() / "corpus"):
        if (candidate / "manifest.json").is_file():
            return candidate
    raise TaskKBError("bundled corpus not found: run from the taskkb checkout (it has corpus/) "
                      "or pass the corpus directory")


def load_corpus(root: Path | None = None) -> Corpus:
    """Read the manifest and every tree it lists."""
    from taskkb.errors import FormatError
    from taskkb.formats import read_file

    root = Path(root) if root is not None else default_corpus_dir()
    manifest = root / "manifest.json"
    try:
        data = json.loads(manifest.read_text(encoding="utf-8"))
        entries = list(data["files"])
        transfer = dict(data["transfer"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise TaskKBError(f"{manifest}: not a taskkb corpus manifest ({exc})") from None
    trees = []
    for entry in entries:
        try:
            trees.append(read_file(root / entry["path"]).tree(entry["tree_id"]))
        except (OSError, FormatError, KeyError) as exc:
            raise TaskKBError(f"{root / entry['path']}: cannot read corpus tree ({exc})") from None
    return Corpus(root, entries, trees, transfer)


@dataclass
class Embedded:
    """One method's vectors of the whole corpus (float64, manifest order) and its model."""

    method: EmbeddingMethod
    vectors: np.ndarray
    model: dict[str, Any]
    seconds: float


def embed_corpus(corpus: Corpus, names: Sequence[str] = METHODS) -> dict[str, Embedded]:
    """Embed every corpus tree with each method (models loaded here, once)."""
    import numpy as np

    from taskkb.methods import get_method

    out: dict[str, Embedded] = {}
    for name in names:
        start = time.perf_counter()
        method = get_method(name)
        batch = method.embed(corpus.trees)
        if any(batch.empty):
            bad = [corpus.entries[i]["tree_id"] for i, e in enumerate(batch.empty) if e]
            raise TaskKBError(f"{name} method: no known word in {', '.join(bad)}")
        out[name] = Embedded(method, np.asarray(batch.vectors, dtype=np.float64),
                             batch.model.as_dict(), time.perf_counter() - start)
    return out
