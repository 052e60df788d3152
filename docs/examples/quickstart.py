"""taskkb's Python API in a few lines: build a knowledge base, query it three ways.

Run from the checkout: ``python docs/examples/quickstart.py [DB]`` (default: a temporary file).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from taskkb.api import pick_tree
from taskkb.kb import KnowledgeBase

CORPUS = Path(__file__).resolve().parents[2] / "corpus"


def main(db: str) -> None:
    with KnowledgeBase(db) as kb:
        report = kb.ingest([str(CORPUS / "train")])  # categories come from corpus/manifest.json
        print(f"stored {report.stored}, duplicates {report.duplicates}")

        query = pick_tree(CORPUS / "test" / "welding" / "w11_stud_weld_bracket.xml")
        print(f"tasks like {query.id}:")
        for r in kb.similar(query, k=3):
            print(f"  {r.rank}. {r.tree} ({r.category}) angular {r.score:.3f}")

        print("tasks like the text 'slice the fish and put it on a plate':")
        for r in kb.similar("slice the fish and put it on a plate", k=3):
            print(f"  {r.rank}. {r.tree} ({r.category}) angular {r.score:.3f}")

        first = kb.store.find_tasks(category="packaging")[0]
        print(f"tasks like stored task {first.id} ({first.tree_id}), re-ranked by magnitude:")
        for r in kb.similar(first.id, k=3, measure="magnitude"):
            print(f"  {r.rank}. {r.tree} magnitude {r.magnitude:.3f} angular {r.angular:.3f}")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(sys.argv[1])
    else:
        with tempfile.TemporaryDirectory() as tmp:
            main(str(Path(tmp) / "kb.sqlite"))
