"""Fuzz the tick simulator: every tree the XML reader gets from an input is run with
outcomes drawn from the input itself (a seeded generator: which leaves fail, tick by
tick), within small bounds. The run must end (a bound may cut it) with a status, every
executed path must be a leaf of the tree, and the bounds must hold; any exception is a
crash (the reader's ``FormatError`` refuses an input before the run).

``python tests/fuzz/fuzz_tick.py [libFuzzer args] [corpus dirs]`` (see harness.py).
"""

from __future__ import annotations

import random
import sys
import zlib
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent))

with atheris.instrument_imports(include=["taskkb"]):
    import taskkb.formats.btcpp
    import taskkb.formats.safexml
    import taskkb.ticking
    import taskkb.tree  # noqa: F401  (the readers import these lazily: instrumented here)
    from taskkb.errors import FormatError
    from taskkb.formats import FormatLimits, read_text
    from taskkb.ticking import Status, run
    from taskkb.tree import format_path

LIMITS = FormatLimits(max_bytes=1 << 20, max_depth=64, max_nodes=2_000, max_includes=4)
MAX_TICKS, MAX_LEAF_TICKS = 50, 500


def test_one_input(data: bytes) -> None:
    """One input: each tree read from it runs to an end within the bounds."""
    try:
        doc = read_text(data, source="fuzz.xml", fmt="xml", limits=LIMITS)
    except FormatError:
        return
    rng = random.Random(zlib.crc32(data))
    for tree in doc.trees:
        leaves = {p for p, n in tree.walk() if not n.children}
        outcomes = {format_path(p): [rng.random() < 0.7 for _ in range(rng.randint(1, 3))]
                    for p in sorted(leaves)}
        result = run(tree, outcomes, max_ticks=MAX_TICKS, max_leaf_ticks=MAX_LEAF_TICKS)
        assert result.status in Status
        assert 1 <= result.ticks <= MAX_TICKS
        assert len(result.executed) <= MAX_LEAF_TICKS
        assert set(result.executed) <= leaves, set(result.executed) - leaves
        assert result.truncated == (result.limit is not None)
        if result.truncated:
            assert result.status is Status.RUNNING


if __name__ == "__main__":
    import harness

    harness.main("tick", test_one_input)
