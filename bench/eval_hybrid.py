"""Every search method on the real corpora, and the sweep that chose hybrid's alphas.

    python bench/eval_hybrid.py ../shared/corpora            # the table (docs/results.md)
    python bench/eval_hybrid.py ../shared/corpora --sweep    # alpha sweep (docs/methods.md)

The sweep varies the dense weight alpha of the fusion (score = (1-alpha) lexical +
alpha dense) for each dense method, on the dev corpora only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taskkb.experiments import retrieval

ALPHAS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("corpora", type=Path)
    parser.add_argument("--sweep", action="store_true")
    parser.add_argument("--dense", default="word,typed,sentence")
    args = parser.parse_args()
    if not args.sweep:
        print(retrieval.render_section(retrieval.evaluate(args.corpora)))
        return
    print("| dense | alpha | Ghzouli P@5 | Ghzouli MAP | btgenbot R@10 | btgenbot MRR | "
          "nav/manip acc |")
    print("|---|---|---|---|---|---|---|")
    for dense in args.dense.split(","):
        for alpha in ALPHAS:
            r = retrieval.evaluate(args.corpora, ("hybrid",), alpha_tree=alpha,
                                   alpha_text=alpha, dense=dense)
            g, b = r["ghzouli"]["hybrid"], r["btgenbot"].get("hybrid", {})
            s = r["separation"].get("hybrid", {})
            print(f"| {dense} | {alpha} | {g['p_at_k']:.3f} | {g['map']:.3f} | "
                  f"{b.get('r_at_10', float('nan')):.3f} | {b.get('mrr', float('nan')):.3f} | "
                  f"{s.get('nc_accuracy', float('nan')):.3f} |", flush=True)


if __name__ == "__main__":
    main()
