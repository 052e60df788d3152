"""Fuzz the BehaviorTree.CPP XML reader: every input is read (``FormatError`` is the only
way to refuse it); what is read is written back as XML and read again, and must give the
same trees (the writer may refuse, with ``FormatError``, what XML cannot carry).

``python tests/fuzz/fuzz_xml.py [libFuzzer args] [corpus dirs]`` (see harness.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent))

with atheris.instrument_imports(include=["taskkb"]):
    import taskkb.formats.btcpp
    import taskkb.formats.btcpp_writer
    import taskkb.formats.safexml
    import taskkb.tree  # noqa: F401  (the readers import these lazily: instrumented here)
    from taskkb.errors import FormatError
    from taskkb.formats import FormatLimits, read_text, write_xml

# Limits a tenth of the defaults: the same checks, reached by smaller inputs.
LIMITS = FormatLimits(max_bytes=1 << 20, max_depth=64, max_nodes=10_000, max_includes=4)


def test_one_input(data: bytes) -> None:
    """One input: read, or refused with a FormatError; what is read survives a round trip."""
    try:
        doc = read_text(data, source="fuzz.xml", fmt="xml", limits=LIMITS)
    except FormatError as exc:
        assert str(exc) and "\n" not in exc.reason, repr(exc.reason)  # one line
        return
    trees = list(doc.trees)
    try:
        text = write_xml(trees)
    except FormatError:
        return
    back = {t.id: t for t in read_text(text, source="back.xml", fmt="xml").trees}
    for tree in trees:
        assert back[tree.id].content_hash == tree.content_hash, tree.id


if __name__ == "__main__":
    import harness

    harness.main("xml", test_one_input)
