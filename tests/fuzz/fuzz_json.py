"""Fuzz the canonical-JSON reader: every input is read or refused with ``FormatError``;
what is read is written back and read again to the same trees.

``python tests/fuzz/fuzz_json.py [libFuzzer args] [corpus dirs]`` (see harness.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent))

with atheris.instrument_imports(include=["taskkb"]):
    import taskkb.formats.jsonfmt
    import taskkb.formats.safexml
    import taskkb.tree  # noqa: F401  (the readers import these lazily: instrumented here)
    from taskkb.errors import FormatError
    from taskkb.formats import FormatLimits, read_text, write_json

LIMITS = FormatLimits(max_bytes=1 << 20, max_depth=64, max_nodes=10_000, max_includes=4)


def test_one_input(data: bytes) -> None:
    """One input: read, or refused with a FormatError; what is read survives a round trip."""
    try:
        doc = read_text(data, source="fuzz.json", fmt="json", limits=LIMITS)
    except FormatError as exc:
        assert str(exc) and "\n" not in exc.reason, repr(exc.reason)
        return
    again = read_text(write_json(list(doc.trees), main=doc.main_tree_id), fmt="json")
    assert again.trees == doc.trees
    assert [t.content_hash for t in again.trees] == [t.content_hash for t in doc.trees]


if __name__ == "__main__":
    import harness

    harness.main("json", test_one_input)
