"""The paper's Section IV, rerun on the bundled corpus: Figs. 6-10 and Table III.

:func:`run_reproduction` embeds the corpus with both methods, runs every experiment, draws
the figures (:mod:`taskkb.experiments.figures`) and writes ``results.json`` and a markdown
report (:mod:`taskkb.experiments.report`). Everything is seeded: the same seed gives the same
numbers on every run.

The corpus and settings are in :mod:`taskkb.experiments.paper_corpus`, the measurements in
:mod:`taskkb.experiments.paper_measures`; their names are re-exported here (a test that
patches one patches it in its own module, where it is read).

    python -m taskkb.experiments.paper --out OUT [--quick] [--seed N] [--docs docs/results.md]
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from taskkb.errors import TaskKBError
from taskkb.experiments.paper_corpus import (
    CATEGORIES,
    FIG7_STRUCTURES,
    INTER_THRESHOLD,
    INTRA_THRESHOLD,
    METHODS,
    PAIR_SCORES,
    PAPER,
    SAME_CATEGORY_SCORE,
    SCORE_NAMES,
    SHORT,
    VALIDATION_PAIRS,
    Corpus,
    Embedded,
    Settings,
    default_corpus_dir,
    embed_corpus,
    load_corpus,
)
from taskkb.experiments.paper_measures import (
    FitResult,
    action_spread,
    category_shares,
    centroid_assignment,
    cluster_agreement,
    fig6_separation,
    fig7_selection,
    fig8_structures,
    fig10_transfer,
    fit_relatedness,
    kb_ranks,
    loo_nearest_centroid,
    misplaced_members,
    pair_dataset,
    pair_score,
    shared_words,
    table3_counts,
    table3_relatedness,
    transfer_numbers,
    transfer_trees,
    word_overlap,
)

# -- the whole run --------------------------------------------------------------------------


def run_experiments(corpus: Corpus, embedded: dict[str, Embedded], st: Settings) -> dict:
    """Every experiment's numbers (the figures are drawn from these), on one BLAS/OpenMP
    thread (see :func:`fit_relatedness`)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _run_experiments(corpus, embedded, st)


def _run_experiments(corpus: Corpus, embedded: dict[str, Embedded], st: Settings) -> dict:
    from taskkb.similarity import angular_matrix

    train = corpus.where(split="train", role="task")
    cats = [e["category"] for e in corpus.entries]
    ids = [e["tree_id"] for e in corpus.entries]
    shown = fig7_selection(corpus)
    fig8 = corpus.where(role="fig8")
    res: dict[str, Any] = {
        "fig6": {"trees": [ids[i] for i in train], "categories": [cats[i] for i in train]},
        "fig7": {"trees": [ids[i] for i in shown], "categories": [cats[i] for i in shown],
                 "shared_words": shared_words(corpus),
                 "structures": list(FIG7_STRUCTURES),
                 "thresholds": {"intra_above": INTRA_THRESHOLD,
                                "inter_below": INTER_THRESHOLD}},
        "fig8": {"trees": [ids[i] for i in fig8]},
        "table3": {"counts_train": table3_counts(corpus, "train"),
                   "counts_test": table3_counts(corpus, "test"),
                   "split": {"train": 435 - VALIDATION_PAIRS, "validation": VALIDATION_PAIRS,
                             "test": len(list(itertools.combinations(
                                 corpus.where(split="test", role="task"), 2)))},
                   "features": "concat(u*v, |u-v|), element-wise",
                   "mlp": {"hidden_layer_sizes": list(st.mlp_hidden), "solver": "sgd",
                           "learning_rate_init": st.mlp_learning_rate,
                           "max_iter": st.mlp_max_iter, "momentum": 0.9, "batch_size": 200,
                           "stopping": "training loss improves < 1e-4 for 10 epochs",
                           "split": "stratified by label, seeded"},
                   "vocabulary": word_overlap(corpus)},
    }
    for name, e in embedded.items():
        v = e.vectors
        res["fig6"][name] = fig6_separation(v[train], [cats[i] for i in train], st)
        sim_shown = angular_matrix(v[shown])
        res["fig7"][name] = {
            "matrix": sim_shown.tolist(),
            "shown": category_shares(sim_shown, [cats[i] for i in shown]),
            "all30": category_shares(angular_matrix(v[train]), [cats[i] for i in train]),
            "action_cosine_mean": action_spread(
                e.method, [corpus.trees[i] for i in train])["cosine_mean"],
        }
        res["fig8"][name] = fig8_structures(v[fig8], [ids[i] for i in fig8])
        res["fig8"][name]["action_spread"] = action_spread(e.method,
                                                           [corpus.trees[i] for i in fig8])
        res["table3"][name] = table3_relatedness(v, corpus, st)
        res["table3"][name]["input_dim"] = 2 * v.shape[1]
    res["fig10"] = fig10_transfer(corpus, embedded)
    return res


def run_reproduction(
    out_dir: Path,
    *,
    quick: bool = False,
    seed: int = 0,
    docs_path: Path | None = None,
    corpus_dir: Path | None = None,
) -> dict:
    """Run Section IV and write ``results.json``, ``results.md`` and ``figures/*.png``.

    Args:
        out_dir: where the outputs go (created).
        quick: the reduced setting (fewer MLP epochs and seeds, small figures).
        seed: seeds the split, the MLP and k-means.
        docs_path: also write the report there (e.g. ``docs/results.md``), with the figures
            copied to ``figures/`` beside it.
        corpus_dir: the corpus (default: the bundled one).

    Returns:
        The results table as a dict (what ``results.json`` holds).
    """
    import shutil

    from taskkb import __version__
    from taskkb.experiments import figures, report

    start = time.perf_counter()
    st = Settings.make(quick, seed)
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    try:
        fig_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TaskKBError(f"{out_dir}: cannot create output directory ({exc.strerror})") from None
    corpus = load_corpus(corpus_dir)
    embedded = embed_corpus(corpus)
    t_embed = time.perf_counter()
    results = run_experiments(corpus, embedded, st)
    t_exp = time.perf_counter()
    results["settings"] = {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in asdict(st).items()}
    results["models"] = {name: e.model for name, e in embedded.items()}
    results["paper"] = PAPER
    drawn = figures.draw_all(results, corpus, fig_dir, dpi=st.dpi)
    t_fig = time.perf_counter()
    results["figures"] = {key: f"figures/{p.name}" for key, p in drawn.items()}
    results["run"] = {
        "taskkb": __version__,
        "corpus": str(corpus.root),
        "seconds": {"embed": round(t_embed - start, 3), "experiments": round(t_exp - t_embed, 3),
                    "figures": round(t_fig - t_exp, 3)},
        "machine": machine_note(),
    }
    previous = docs_path.read_text(encoding="utf-8") if docs_path and docs_path.is_file() else None
    results["run"]["seconds"]["total"] = round(time.perf_counter() - start, 3)
    (out_dir / "results.json").write_text(json.dumps(_jsonable(results), indent=1) + "\n",
                                          encoding="utf-8")
    (out_dir / "results.md").write_text(report.render(results, previous=None), encoding="utf-8")
    if docs_path is not None:
        docs_path = Path(docs_path)
        docs_fig = docs_path.parent / "figures"
        docs_fig.mkdir(parents=True, exist_ok=True)
        for p in drawn.values():
            shutil.copyfile(p, docs_fig / p.name)
        docs_path.write_text(report.render(results, previous=previous), encoding="utf-8")
    return _jsonable(results)


def machine_note() -> str:
    """CPU count and Python version, for the timing line."""
    import os
    import platform

    return f"{os.cpu_count()} CPUs, Python {platform.python_version()}, {platform.machine()}"


def _jsonable(value: Any) -> Any:
    """Plain JSON types all the way down (numpy scalars and arrays, tuples, NaN -> None)."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m taskkb.experiments.paper --out DIR [--quick] [--seed N] [--docs PATH]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m taskkb.experiments.paper",
                                     description="Rerun the paper's Section IV.")
    parser.add_argument("--out", type=Path, default=Path("reproduction"),
                        help="output directory (default: ./reproduction)")
    parser.add_argument("--quick", action="store_true", help="reduced setting (for tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--docs", type=Path, default=None,
                        help="also write the report here (e.g. docs/results.md)")
    parser.add_argument("--corpus", type=Path, default=None, help="corpus directory")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        res = run_reproduction(args.out, quick=args.quick, seed=args.seed,
                               docs_path=args.docs, corpus_dir=args.corpus)
    except TaskKBError as exc:
        print(f"taskkb: {exc}", file=sys.stderr)
        return 1
    from taskkb.experiments.report import summary_lines

    for line in summary_lines(res):
        print(line)
    print(f"wrote {args.out / 'results.json'}, {args.out / 'results.md'} and "
          f"{len(res['figures'])} figures in {time.perf_counter() - start:.1f} s")
    return 0


__all__ = [
    "CATEGORIES",
    "FIG7_STRUCTURES",
    "INTER_THRESHOLD",
    "INTRA_THRESHOLD",
    "METHODS",
    "PAIR_SCORES",
    "PAPER",
    "SAME_CATEGORY_SCORE",
    "SCORE_NAMES",
    "SHORT",
    "VALIDATION_PAIRS",
    "Corpus",
    "Embedded",
    "FitResult",
    "Settings",
    "action_spread",
    "category_shares",
    "centroid_assignment",
    "cluster_agreement",
    "default_corpus_dir",
    "embed_corpus",
    "fig6_separation",
    "fig7_selection",
    "fig8_structures",
    "fig10_transfer",
    "fit_relatedness",
    "kb_ranks",
    "load_corpus",
    "loo_nearest_centroid",
    "machine_note",
    "main",
    "misplaced_members",
    "pair_dataset",
    "pair_score",
    "run_experiments",
    "run_reproduction",
    "shared_words",
    "table3_counts",
    "table3_relatedness",
    "transfer_numbers",
    "transfer_trees",
    "word_overlap",
]


if __name__ == "__main__":
    sys.exit(main())
