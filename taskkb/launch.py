"""The ``taskkb`` console script: one query by id answered before click loads, else the CLI.

``taskkb similar --id N`` is what a robot or a script asks most, one process per question,
so its start-up is most of its time. When the command line is exactly such a question
(the options below, nothing else) this module answers it through :mod:`taskkb.quick`,
which steps aside (None) whenever it cannot give the full path's answers exactly. Every
other command line, and every case the quick path steps aside from, goes to
:func:`taskkb.cli.main` unchanged, which also owns the help and every error message.
Both print through :mod:`taskkb.views`, so the output is the same (a test compares them).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence
from typing import NamedTuple

_INT = re.compile(r"[0-9]{1,18}")

_GLOBAL = {"--db": "db", "--index": "index"}
_SIMILAR = {"--id": "id", "-k": "k", "--method": "method", "--measure": "measure",
            "--dense": "dense"}
_CHOICES = {"index": ("flat",), "method": ("word", "hybrid"),
            "measure": ("angular", "magnitude"), "dense": ("word",)}


class QuickQuestion(NamedTuple):
    """A ``similar --id`` command line the quick path may answer."""

    db: str | None
    task_id: int
    k: int
    method: str
    measure: str
    as_json: bool


def _options(args: Sequence[str], names: dict[str, str], flags: Sequence[str] = ()
             ) -> tuple[dict[str, str], set[str]] | None:
    """``--opt value`` / ``--opt=value`` pairs and flags; None on anything else or twice."""
    values: dict[str, str] = {}
    seen: set[str] = set()
    i = 0
    while i < len(args):
        arg = args[i]
        name, eq, value = arg.partition("=")
        if arg in flags and arg not in seen:
            seen.add(arg)
            i += 1
            continue
        key = names.get(name)
        if key is None or key in values:
            return None
        if eq:
            if not name.startswith("--"):
                return None
            i += 1
        elif i + 1 < len(args):
            value = args[i + 1]
            i += 2
        else:
            return None
        values[key] = value
    return values, seen


def quick_question(args: Sequence[str], environ: dict[str, str] | os._Environ[str]
                   ) -> QuickQuestion | None:
    """The question when ``args`` is exactly ``[--db X] [--index flat] similar --id N
    [-k K] [--method word|hybrid] [--measure M] [--dense word] [--json]``; else None."""
    try:
        at = list(args).index("similar")
    except ValueError:
        return None
    head = _options(args[:at], _GLOBAL)
    tail = _options(args[at + 1 :], _SIMILAR, flags=("--json",))
    if head is None or tail is None:
        return None
    values = {**head[0], **tail[0]}
    values.setdefault("index", environ.get("TASKKB_INDEX", "flat"))
    for key, allowed in _CHOICES.items():
        if values.get(key, allowed[0]) not in allowed:
            return None
    if "id" not in values or not _INT.fullmatch(values["id"]):
        return None
    k = values.get("k", "10")
    if not _INT.fullmatch(k) or int(k) < 1:
        return None
    db = values.get("db", environ.get("TASKKB_DB"))
    return QuickQuestion(db, int(values["id"]), int(k), values.get("method", "hybrid"),
                         values.get("measure", "angular"), "--json" in tail[1])


def answer(question: QuickQuestion) -> list[str] | None:
    """The lines ``taskkb`` prints for the question, or None when the quick path steps
    aside."""
    from taskkb.quick import similar_by_id

    results = similar_by_id(question.db, question.task_id, question.k,
                            method=question.method, measure=question.measure)
    if results is None:
        return None
    if question.as_json:
        import json

        from taskkb.views import results_json

        return [json.dumps(results_json(results, False))]
    from taskkb.views import results_table

    return results_table(results, question.method, question.measure)


def main() -> None:
    """Console-script entry point."""
    question = quick_question(sys.argv[1:], os.environ)
    if question is not None and "numpy" not in sys.modules:
        # One query is one matrix-vector product (about 2 ms at 100k on one core): the
        # BLAS's extra threads cost more to start, and on a busy machine to wait for.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    lines = None if question is None else answer(question)
    if lines is None:
        from taskkb.cli import main as cli_main

        cli_main()
        return
    try:
        sys.stdout.write("\n".join(lines) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # `taskkb similar --id 3 | head -1`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)  # as the CLI does


if __name__ == "__main__":
    main()
