"""Compare the embedding methods on the real corpora (../shared/corpora).

Usage::

    python bench/eval_methods.py [--corpora DIR] [--methods word,sentence,typed,tfidf]
                                 [--write docs/results.md] [--json OUT] [--grid]

Prints same-repository retrieval (precision@5, MAP) and navigation/manipulation separation
per method; ``--write`` fills the "Beyond the paper: real trees" section of the results
file; ``--grid`` also prints the typed method's sensitivity to its parameters (angle,
strength, marker), with precision@5 on two disjoint halves of the queries (split by a hash
of the repository owner) so that a choice made on one half can be checked on the other.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from taskkb.experiments import realcorpus as rc  # noqa: E402


def owner_half(labels: list[set[str]], half: int) -> list[set[str]]:
    """Labels with the queries of the other half of owners made unanswerable."""
    out = []
    for i, lab in enumerate(labels):
        owners = {x.split("/")[0] for x in lab}
        keep = all(int(hashlib.sha256(o.encode()).hexdigest(), 16) % 2 == half for o in owners)
        out.append(lab if keep else {f"__other_{i}"})
    return out


def grid(corpora: Path) -> None:
    """The typed method over a grid of its parameters."""
    from taskkb.encoders import load_word_vectors
    from taskkb.methods.typed import TypedMethod

    wv = load_word_vectors()
    ret = rc.load_ghzouli(corpora / rc.GHZOULI)
    sep = rc.load_separation(corpora)
    trees, labels = [it.tree for it in ret.items], [it.labels for it in ret.items]
    halves = owner_half(labels, 0), owner_half(labels, 1)
    stree, scls = [it.tree for it in sep.items], [next(iter(it.labels)) for it in sep.items]
    print("angle strength marker | p@5 MAP | p@5 half0 half1 | nc balanced silhouette")
    settings = [(0.0, 0.0, 0.0)] + [
        (a, s, m) for a in (math.pi / 4, math.pi / 2, math.pi) for s in (0.1, 0.25, 0.5, 1.0)
        for m in (0.0, 0.25)
    ]
    for angle, strength, marker in settings:
        m = TypedMethod(vectors=wv, angle=angle, strength=strength, marker=marker)
        v = m.embed(trees).vectors
        r = rc.retrieval_scores(v, labels)
        h0, h1 = (rc.retrieval_scores(v, h)["p_at_k"] for h in halves)
        s = rc.separation_scores(m.embed(stree).vectors, scls)
        print(f"{angle:5.3f} {strength:4.2f} {marker:4.2f} | {r['p_at_k']:.3f} {r['map']:.3f} "
              f"| {h0:.3f} {h1:.3f} | {s['nc_accuracy']:.3f} {s['balanced_accuracy']:.3f} "
              f"{s['silhouette']:.3f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpora", type=Path, default=ROOT.parent / "shared" / "corpora")
    parser.add_argument("--methods", default=",".join(rc.DEFAULT_METHODS))
    parser.add_argument("--write", type=Path, help="results file to fill (docs/results.md)")
    parser.add_argument("--json", type=Path, help="write the results as JSON here")
    parser.add_argument("--grid", action="store_true", help="typed parameter sensitivity")
    args = parser.parse_args(argv)
    if not (args.corpora / rc.GHZOULI).is_dir():
        print(f"no corpora at {args.corpora}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results = rc.evaluate_real_corpora(args.corpora, tuple(args.methods.split(",")))
    print(rc.render_section(results))
    print(f"({time.perf_counter() - t0:.1f} s)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    if args.write:
        rc.write_section(results, args.write)
    if args.grid:
        grid(args.corpora)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
